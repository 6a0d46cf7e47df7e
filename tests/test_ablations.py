"""Ablation/baseline rows: each builds through ``models.build_network``, changes what the paper
changes, and has the parameter count the paper's comparison needs (shapes only)."""

import functools

import jax
import pytest

from robotics_transformer import baselines, models
from robotics_transformer.configs import ablations
from robotics_transformer.summary import count_parameters
from robotics_transformer.transformer_network import TransformerNetwork


@functools.lru_cache(maxsize=None)
def _built(row, base):
  config = ablations.get_config(row, base)
  network = models.build_network(config.model)
  shapes = jax.eval_shape(
      lambda: models.init_variables(network, config.model, jax.random.PRNGKey(0)))
  return config, network, count_parameters(shapes)["trainable"]


@pytest.mark.parametrize("row", ablations.ROWS)
def test_every_row_builds(row):
  config, network, _ = _built(row, "tiny")
  assert config.name == f"tiny/{row}"
  expected = models.ARCHITECTURES[config.model.get("architecture", "rt1")]
  assert type(network) is expected  # pylint: disable=unidiomatic-typecheck


def test_rows_change_what_the_paper_changes():
  rt1 = _built("rt1", "tiny")[1]
  assert _built("no_history", "tiny")[1].time_sequence_length == 1 != rt1.time_sequence_length
  assert _built("no_token_learner", "tiny")[1].tokens_per_image == 3 * 3  # 96 -> 3 x 3
  assert _built("small_transformer", "tiny")[1].num_layers == rt1.num_layers // 2
  assert isinstance(_built("autoregressive_actions", "tiny")[1],
                    baselines.AutoregressiveTransformerNetwork)
  assert isinstance(_built("continuous_actions", "tiny")[1],
                    baselines.ContinuousTransformerNetwork)
  assert _built("no_pretraining", "tiny")[0].model == _built("rt1", "tiny")[0].model
  bcz = _built("bcz", "rt1")[1]
  assert tuple(bcz.resnet_widths) == (64, 128, 256, 512) and not isinstance(
      bcz, TransformerNetwork)
  gato = _built("gato", "rt1")[1]
  assert gato.tokens_per_image == 1 + 18 * 18 and gato.tokens_per_action == 11


def test_parameter_counts_at_rt1_scale():
  count = lambda row: _built(row, "rt1")[2]
  assert 34e6 < count("rt1") < 36e6  # the paper: 35M
  for row in ("gato", "bcz_xl"):  # "similar size" to RT-1 (paper: Gato 37M, BC-Z XL)
    assert abs(count(row) / count("rt1") - 1) < 0.1, row
  assert 11e6 < count("bcz") < 14e6  # ResNet-18 (11.2M) + FiLM + head
  assert 0.6 < count("small_transformer") / count("rt1") < 0.8  # paper: 35M -> 21-25M


@pytest.mark.parametrize("base", ["tiny", "small"])
def test_gato_matches_rt1_size_at_the_small_bases(base):
  # The paper compares a Gato of about RT-1's size (37M vs 35M); each base keeps that ratio,
  # and Gato sees the EfficientNet's input size in whole 16 x 16 patches.
  rt1, gato = _built("rt1", base), _built("gato", base)
  assert abs(gato[2] / rt1[2] - 1) < 0.1, (gato[2], rt1[2])
  side = rt1[0].model.image_resolution // 16
  assert gato[1].tokens_per_image == 1 + side * side


def test_training_config_pretraining_flag_and_window():
  config = ablations.training_config("no_history", "tiny", pretrained_efficientnet="/w")
  assert config.data.time_sequence_length == config.model.time_sequence_length == 1
  assert config.train.pretrained_efficientnet == "/w"
  for row in ("no_pretraining", "bcz", "gato"):
    assert ablations.training_config(row, "tiny", "/w").train.pretrained_efficientnet == ""


def test_unknown_names():
  with pytest.raises(ValueError, match="unknown row"):
    ablations.get_config("rt2")
  config = ablations.get_config("rt1")
  config.model.architecture = "rt2"
  with pytest.raises(ValueError, match="architecture"):
    models.build_network(config.model)
