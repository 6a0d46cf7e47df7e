"""The training config's validation pass: each bad value named with the expected and found
value, all at once, before anything runs; the unknown-override message."""

import ml_collections
import pytest

from robotics_transformer.configs import training
from robotics_transformer.train_lib import config_checks


def _config(**changes):
  config = training.get_config("tiny")
  for dotted, value in changes.items():
    *parents, leaf = dotted.split("__")
    node = config
    for part in parents:
      node = node[part]
    node[leaf] = value
  return config


@pytest.mark.parametrize("field,value,expected", [
    ("train__num_train_steps", -5, "an integer >= 1"),
    ("train__checkpoint_every_steps", 0, "an integer >= 1"),
    ("train__log_every_steps", 0, "an integer >= 1"),
    ("data__batch_size", 0, "an integer >= 1"),
    ("data__batch_size", -2, "an integer >= 1"),
    ("train__eval_every_steps", -1, "an integer >= 0"),
    ("data__invalid_episodes", "ignore", r"one of \('raise', 'skip'\)"),
])
def test_each_bad_value_names_its_field(field, value, expected):
  name = "config." + field.replace("__", ".")
  with pytest.raises(config_checks.ConfigError,
                     match=rf"1 invalid config value\(s\):\n  {name}: expected {expected}, "
                           rf"got {value!r}"):
    config_checks.check_config(_config(**{field: value}))


def test_every_problem_is_listed_at_once():
  problems = config_checks.config_problems(_config(train__num_train_steps=0,
                                                   data__batch_size=0))
  assert problems == ["config.train.num_train_steps: expected an integer >= 1, got 0",
                      "config.data.batch_size: expected an integer >= 1, got 0"]


def test_image_size_changed_on_the_model_only_is_refused():
  # training.get_config ties the data's fields to the model's (one change sets both), so the
  # mismatch needs an untied copy, as a config read back from a JSON record is.
  config = ml_collections.ConfigDict(_config().to_dict())
  config.model.image_height = 32
  assert config.data.image_height != 32
  with pytest.raises(config_checks.ConfigError,
                     match=rf"config.data.image_height: expected 32 \(the value of "
                           rf"config.model.image_height; set both\), got "
                           rf"{config.data.image_height}"):
    config_checks.check_config(config)
  config.data.image_height = 32
  config_checks.check_config(config)


def test_relations_between_fields():
  config = _config(train__accumulation_steps=3)
  assert config.data.batch_size % 3
  problems = config_checks.config_problems(config)
  assert problems == [f"config.data.batch_size: expected a multiple of "
                      f"config.train.accumulation_steps (3), got {config.data.batch_size}"]
  config = _config(train__num_train_steps=10)
  config.train.optimizer.schedule = "warmup_cosine"
  config.train.optimizer.warmup_steps = 10
  assert config_checks.config_problems(config) == [
      "config.train.num_train_steps: expected more than config.train.optimizer.warmup_steps "
      "(10) with the warmup_cosine schedule, got 10"]


@pytest.mark.parametrize("name", ["tiny", "rt1", "rt1_multirobot", "rt1,original"])
def test_shipped_configs_pass(name):
  assert config_checks.config_problems(training.get_config(name)) == []


def test_unknown_override_message_names_the_argument():
  message = config_checks.unknown_override_message(
      KeyError("'bogus'"), ["prog", "--workdir=x", "--config.train.bogus=3"])
  assert message.startswith("unknown config field 'bogus' in --config.train.bogus=3")
