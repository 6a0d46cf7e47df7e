"""configs/training.py: this project's recipe vs the original's (the RT-1 paper / gin config),
what the embedded default evaluates, and how ablation rows inherit the recipe."""

import pytest

from robotics_transformer.configs import ablations, training


@pytest.mark.parametrize("model", ["tiny", "rt1"])
def test_project_recipe(model):
  config = training.get_config(model)
  assert config.model.float_decoding == "bin_centre"
  assert config.model.batch_norm_momentum == 0.9
  assert config.train.loss_normalization == "per_target"
  assert config.train.optimizer.schedule == "warmup_cosine"
  assert config.data.mask_last_step is False      # the terminate label reaches the loss


@pytest.mark.parametrize("model", ["tiny", "rt1"])
def test_original_recipe(model):
  config = training.get_config(f"{model},original")
  optim = config.train.optimizer
  assert (optim.name, optim.learning_rate, optim.schedule, optim.eps) == (
      "adam", 1e-4, "constant", 1e-7)
  assert config.train.loss_normalization == "original"
  assert config.data.mask_last_step is True
  assert config.model.float_decoding == "bin_lower_edge"
  assert config.model.batch_norm_momentum == 0.99


def test_released_model_configs_keep_the_original_behaviour():
  """A converted official checkpoint is built from these (convert_tf / convert_oxe)."""
  from robotics_transformer import configs
  for name in ("rt1", "rt1_multirobot", "rt1x", "small", "tiny"):
    model = configs.get_config(name).model
    assert model.float_decoding == "bin_lower_edge" and model.batch_norm_momentum == 0.99


def test_unknown_recipe():
  with pytest.raises(ValueError, match="recipe must be one of"):
    training.get_config("tiny,fast")


def test_ablation_rows_inherit_the_recipe_where_their_network_has_the_fields():
  config = ablations.training_config("autoregressive_actions")
  assert config.model.float_decoding == "bin_centre"
  assert config.model.batch_norm_momentum == 0.9
  gato = ablations.training_config("gato")
  assert gato.model.float_decoding == "bin_centre" and "batch_norm_momentum" not in gato.model
  bcz = ablations.training_config("bcz")
  assert "float_decoding" not in bcz.model and "batch_norm_momentum" not in bcz.model


def test_embedded_default_evaluates_with_the_tasks_own_limits():
  config = training.get_config("tiny")
  assert config.sim_eval.max_steps == 0      # 0: every task's own step limit
  assert config.demo_data.enabled


def test_gpu_recipe_trains_and_evaluates_every_seen_skill_on_balanced_demos():
  """``small``: demos of the suite it is scored on, one skill per round of the schedule (a
  skill-weighted rate over a task-count schedule would give the drawers 0.6% of the demos)."""
  config = training.get_config("small")
  assert config.sim_eval.suite == "seen" and config.demo_data.enabled
  assert config.demo_data.schedule == "skills"
  assert (config.data.image_height, config.data.image_width) == (
      config.model.image_height, config.model.image_width) == (128, 160)
  assert config.sim_eval.max_steps == 0
  assert 0 < config.sim_eval.every_steps <= config.train.num_train_steps
  assert config.model.float_decoding == "bin_centre"


SHARED = ("image_height", "image_width", "time_sequence_length")


@pytest.mark.parametrize("name", ["tiny", "small", "rt1", "rt1_multirobot", "rt1x",
                                  "tiny,original"])
def test_data_shares_the_models_image_size_and_window(name):
  config = training.get_config(name)
  for field, value in zip(SHARED, (48, 56, 3)):
    config.model[field] = value
    assert config.data[field] == value, field
  config.data.image_height = 40  # either side sets both
  assert config.model.image_height == 40


def test_command_line_override_of_the_model_sets_the_data(monkeypatch):
  import pathlib
  import sys

  from absl import flags
  from ml_collections import config_flags
  path = pathlib.Path(training.__file__)
  # As train.py: config_flags reads the overrides off sys.argv when the flag is defined.
  argv = ["prog", f"--config={path}:tiny", "--config.model.image_height=48",
          "--config.model.time_sequence_length=2"]
  monkeypatch.setattr(sys, "argv", argv)
  fv = flags.FlagValues()
  config_flags.DEFINE_config_file("config", f"{path}:tiny", flag_values=fv, lock_config=True)
  fv(argv)
  assert (fv.config.data.image_height, fv.config.data.time_sequence_length) == (48, 2)
  assert fv.config.data.image_width == fv.config.model.image_width == 80


@pytest.mark.parametrize("build", [
    lambda: training.get_config("rt1"),
    lambda: ablations.training_config("no_history", "tiny"),
    lambda: ablations.training_config("bcz", "rt1"),
])
def test_ties_leave_the_config_records_as_plain_values(build):
  """to_dict / JSON (what checkpoints and policy folders record) hold the values, exactly as
  an untied copy of the same config does."""
  import json

  import ml_collections
  config = build()
  untied = ml_collections.ConfigDict(config.to_dict())
  assert config.to_dict() == untied.to_dict()
  assert config.to_json(sort_keys=True) == untied.to_json(sort_keys=True)
  assert (config.to_json_best_effort(indent=2, sort_keys=True)
          == untied.to_json_best_effort(indent=2, sort_keys=True))
  record = json.loads(config.to_json())
  for field in SHARED:
    assert record["data"][field] == record["model"][field] == config.model[field]
    assert type(record["data"][field]) is int


def test_ablation_rows_keep_the_tie():
  config = ablations.training_config("no_history", "tiny")
  assert config.data.time_sequence_length == config.model.time_sequence_length == 1
  config.model.image_width = 96
  assert config.data.image_width == 96
