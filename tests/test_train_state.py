"""Optimiser construction against formulas: warmup + cosine values, frozen EfficientNet leaves
(FiLM excluded) untouched by the update, weight-decay / unknown-name errors, initial state."""

import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from robotics_transformer.configs import training
from robotics_transformer.sequence_agent import train_state as ts


def optim(**changes) -> ml_collections.ConfigDict:
  config = training.original_optimizer_config()
  config.update(changes)
  return config


def fake_params():
  leaf = lambda: jnp.ones((2,))  # noqa: E731
  return {
      "image_tokenizer": {"tokenizer": {
          "net": {"block1a": {"kernel": leaf()}, "block1a_film": {"kernel": leaf()},
                  "stem_conv": {"kernel": leaf()}},
          "film_layer": {"kernel": leaf()}}},
      "transformer": {"kernel": leaf()},
  }


def test_warmup_cosine_schedule():
  schedule = ts.learning_rate_schedule(
      optim(schedule="warmup_cosine", warmup_steps=10, learning_rate=1e-3,
            end_learning_rate_factor=0.1), num_train_steps=110)
  np.testing.assert_allclose(schedule(0), 0.0)
  np.testing.assert_allclose(schedule(5), 0.5e-3, rtol=1e-6)
  for step in (10, 60, 110):
    progress = (step - 10) / 100
    expected = 1e-4 + (1e-3 - 1e-4) * 0.5 * (1 + math.cos(math.pi * progress))
    np.testing.assert_allclose(schedule(step), expected, rtol=1e-5)
  assert float(ts.learning_rate_schedule(optim(), 10)(7)) == pytest.approx(1e-4)


def test_frozen_efficientnet_is_not_updated():
  params = fake_params()
  tx, _ = ts.make_optimizer(optim(freeze_efficientnet=True, learning_rate=0.1), 10, params)
  grads = jax.tree_util.tree_map(jnp.ones_like, params)
  updates, _ = tx.update(grads, tx.init(params), params)
  net = updates["image_tokenizer"]["tokenizer"]["net"]
  np.testing.assert_array_equal(net["block1a"]["kernel"], 0.0)
  np.testing.assert_array_equal(net["stem_conv"]["kernel"], 0.0)
  for trained in (net["block1a_film"]["kernel"], updates["transformer"]["kernel"],
                  updates["image_tokenizer"]["tokenizer"]["film_layer"]["kernel"]):
    np.testing.assert_allclose(trained, -0.1, rtol=1e-5)  # Adam's first step: -lr * sign
  old = {"a": fake_params()}["a"]
  new = jax.tree_util.tree_map(lambda x: x + 1, old)
  kept = ts.keep_frozen_statistics(old, new)
  np.testing.assert_array_equal(kept["image_tokenizer"]["tokenizer"]["net"]["block1a"]["kernel"], 1)
  np.testing.assert_array_equal(kept["transformer"]["kernel"], 2)


def test_clipping_and_adamw():
  params = {"w": jnp.array([1.0, 1.0])}
  tx, _ = ts.make_optimizer(optim(name="adamw", weight_decay=0.5, learning_rate=0.1,
                                  grad_clip_norm=1.0), 10, params)
  updates, _ = tx.update({"w": jnp.array([30.0, 40.0])}, tx.init(params), params)
  # Clipped to norm 1 (direction kept); Adam's first step is lr * sign; decay lr * wd * p.
  np.testing.assert_allclose(updates["w"], [-0.1 - 0.05, -0.1 - 0.05], rtol=1e-5)


def test_errors():
  with pytest.raises(ValueError, match="adamw"):
    ts.make_optimizer(optim(weight_decay=0.1), 10, {"w": jnp.ones(1)})
  with pytest.raises(ValueError, match="optimizer.name"):
    ts.make_optimizer(optim(name="sgd"), 10, {"w": jnp.ones(1)})
  with pytest.raises(ValueError, match="schedule"):
    ts.make_optimizer(optim(schedule="linear"), 10, {"w": jnp.ones(1)})
  with pytest.raises(ValueError, match="warmup_steps"):
    ts.make_optimizer(optim(schedule="warmup_cosine", warmup_steps=10), 10, {"w": jnp.ones(1)})
  with pytest.raises(ValueError, match="no EfficientNet"):
    ts.make_optimizer(optim(freeze_efficientnet=True), 10, {"w": jnp.ones(1)})


def test_create_train_state():
  params = fake_params()
  tx, _ = ts.make_optimizer(optim(), 10, params)
  state = ts.create_train_state({"params": params}, tx, jax.random.PRNGKey(0))
  assert int(state.step) == 0 and state.batch_stats == {}
  assert state.variables["params"] is state.params
  assert ts.is_frozen_path(("image_tokenizer", "tokenizer", "net", "top_conv", "kernel"))
  assert not ts.is_frozen_path(("image_tokenizer", "tokenizer", "net", "block2a_film", "k"))
