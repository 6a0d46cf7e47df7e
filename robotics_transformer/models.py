"""Builds the network from a config and initialises its variables."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from robotics_transformer import baselines, specs
from robotics_transformer.transformer_network import TransformerNetwork

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}

# Fields of a model config that are not TransformerNetwork constructor arguments.
_INPUT_FIELDS = ("image_height", "image_width", "dtype", "architecture")

# ``model.architecture`` -> network class ("rt1" when the field is absent).
ARCHITECTURES = {"rt1": TransformerNetwork, **baselines.ARCHITECTURES}


def compute_dtype(name: str) -> Any:
  if name not in _DTYPES:
    raise ValueError(f"model.dtype must be one of {list(_DTYPES)}, got {name!r}")
  return _DTYPES[name]


def build_network(model_config: ml_collections.ConfigDict, **overrides) -> nn.Module:
  """The network of ``config.model`` (released action spec and order): the class named by
  ``model.architecture`` (``ARCHITECTURES``; default "rt1", TransformerNetwork)."""
  architecture = model_config.get("architecture", "rt1")
  if architecture not in ARCHITECTURES:
    raise ValueError(f"model.architecture must be one of {sorted(ARCHITECTURES)}, got "
                     f"{architecture!r}")
  kwargs = {k: v for k, v in model_config.items() if k not in _INPUT_FIELDS}
  kwargs["dtype"] = compute_dtype(model_config.dtype)
  kwargs.update(overrides)
  return ARCHITECTURES[architecture](**kwargs)


def dummy_observations(model_config: ml_collections.ConfigDict, batch_size: int = 1,
                       time_steps: int | None = None) -> dict[str, jax.Array]:
  """Zero observations of the config's ``specs.rt1_observation_spec``: [B, T, ...] (or
  [B, ...] with time_steps=0)."""
  lead = (batch_size,) if time_steps == 0 else (
      batch_size, time_steps or model_config.time_sequence_length)
  spec = specs.rt1_observation_spec(model_config.image_height, model_config.image_width)
  return {key: jnp.asarray(value) for key, value in specs.zero_values(spec, lead).items()}


def dummy_actions(network: TransformerNetwork, batch_size: int, time_steps: int
                  ) -> dict[str, jax.Array]:
  """Valid actions (mid-range floats, 'continue' one-hot) of shape [B, T, dim]."""
  actions = {}
  for key, spec in network.action_tokenizer.action_spec.items():
    shape = (batch_size, time_steps) + spec.shape
    if spec.is_discrete:
      actions[key] = jnp.zeros(shape, jnp.int32).at[..., min(1, spec.shape[0] - 1)].set(1)
    else:
      actions[key] = jnp.zeros(shape, jnp.float32)
  return actions


def init_variables(network: TransformerNetwork, model_config: ml_collections.ConfigDict,
                   rng: jax.Array) -> dict[str, Any]:
  """``{"params": ..., "batch_stats": ...}`` from the training call on dummy inputs.

  Jitted: eager Flax init compiles one small program per operation, which is far slower.
  """
  obs = dummy_observations(model_config)
  actions = dummy_actions(network, 1, model_config.time_sequence_length)
  return jax.jit(lambda r: network.init({"params": r}, obs, actions, train=False))(rng)
