"""Continuous action outputs: a regression (MSE) or diagonal-Gaussian head instead of RT-1's
256-bin action tokens (the paper's "RT-1 w/ continuous actions" ablation and BC-Z).

Float action dimensions are predicted in the spec's bounds rescaled to [-1, 1]
(``normalize``/``denormalize``); discrete keys (``terminate_episode``) keep a categorical
output (logits over the one-hot classes). The per-frame loss averages one term per action
dimension, as RT-1 averages its cross-entropy over the action tokens:

    loss = (sum_d l_d + sum_k CE_k) / A,   A = float dims + discrete keys (11 for RT-1)

with ``l_d = (mu_d - y_d)^2`` for ``"mse"`` and the Gaussian negative log-likelihood
``((y_d - mu_d) / sigma_d)^2 / 2 + log sigma_d + log(2 pi) / 2`` for ``"gaussian"``. Inference
is deterministic: the mean (clipped to the bounds) and the most likely class.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from robotics_transformer import specs as specs_lib
from robotics_transformer.tokenizers.action_tokenizer import RT1ActionTokenizer

LOSS_TYPES = ("mse", "gaussian")
LOG_STD_RANGE = (-5.0, 2.0)


def action_tokenizer(action_spec: Mapping[str, specs_lib.BoundedArraySpec] | None,
                     action_order: Sequence[str] | None, vocab_size: int
                     ) -> RT1ActionTokenizer:
  """The RT-1 tokenizer of a spec (None: the released spec and order), as TransformerNetwork
  builds it. Continuous models use it for the token accuracy metrics only."""
  spec = action_spec if action_spec is not None else specs_lib.rt1_action_spec()
  order = action_order
  if order is None and action_spec is None:
    order = specs_lib.RT1_ACTION_ORDER
  return RT1ActionTokenizer(spec, vocab_size, order)


class ContinuousActions:
  """Action dict <-> normalised float vector + class indices, and the per-frame loss.

  Args:
    action_spec: key -> rank-1 BoundedArraySpec.
    action_order: key order of the float vector (every key once).
    loss_type: "mse" or "gaussian" (module docstring).
  """

  def __init__(self, action_spec: Mapping[str, specs_lib.BoundedArraySpec],
               action_order: Sequence[str], loss_type: str = "mse"):
    if loss_type not in LOSS_TYPES:
      raise ValueError(f"loss_type must be one of {LOSS_TYPES}, got {loss_type!r}")
    if sorted(action_order) != sorted(action_spec):
      raise ValueError(f"action_order {list(action_order)} must name every action_spec key "
                       f"{sorted(action_spec)} once")
    self.action_spec = dict(action_spec)
    self.loss_type = loss_type
    self.float_keys = tuple(k for k in action_order if not action_spec[k].is_discrete)
    self.discrete_keys = tuple(k for k in action_order if action_spec[k].is_discrete)
    self.float_dims = sum(action_spec[k].shape[0] for k in self.float_keys)
    self.num_classes = {k: action_spec[k].shape[0] for k in self.discrete_keys}

  @property
  def num_terms(self) -> int:
    """A: the number of per-dimension loss terms."""
    return self.float_dims + len(self.discrete_keys)

  def _bounds(self) -> tuple[jax.Array, jax.Array]:
    lo = jnp.concatenate([jnp.broadcast_to(jnp.asarray(self.action_spec[k].minimum, jnp.float32),
                                           self.action_spec[k].shape) for k in self.float_keys])
    hi = jnp.concatenate([jnp.broadcast_to(jnp.asarray(self.action_spec[k].maximum, jnp.float32),
                                           self.action_spec[k].shape) for k in self.float_keys])
    return lo, hi

  def normalize(self, actions: Mapping[str, jax.Array]) -> jax.Array:
    """Float keys of ``actions`` ([..., dim] each) -> [..., float_dims] in [-1, 1] (clipped)."""
    missing = [k for k in self.float_keys + self.discrete_keys if k not in actions]
    if missing:
      raise KeyError(f"actions are missing keys {missing}; got {sorted(actions)}")
    lo, hi = self._bounds()
    x = jnp.concatenate([jnp.asarray(actions[k], jnp.float32) for k in self.float_keys], -1)
    return 2.0 * (jnp.clip(x, lo, hi) - lo) / (hi - lo) - 1.0

  def denormalize(self, x: jax.Array) -> dict[str, jax.Array]:
    """[..., float_dims] in [-1, 1] (clipped) -> the float keys of an action dict."""
    lo, hi = self._bounds()
    x = lo + (jnp.clip(x, -1.0, 1.0) + 1.0) * 0.5 * (hi - lo)
    out, start = {}, 0
    for k in self.float_keys:
      n = self.action_spec[k].shape[0]
      out[k] = x[..., start:start + n]
      start += n
    return out

  def decode(self, head: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
    """Head outputs -> action dict (mean; most likely class as an int32 one-hot)."""
    actions = self.denormalize(head["mean"])
    for k, n in self.num_classes.items():
      actions[k] = jax.nn.one_hot(jnp.argmax(head["logits"][k], -1), n, dtype=jnp.int32)
    return actions

  def loss(self, head: Mapping[str, jax.Array], actions: Mapping[str, jax.Array]) -> jax.Array:
    """Per-frame loss [...] (module docstring) of head outputs against target actions."""
    target = self.normalize(actions)
    if self.loss_type == "mse":
      per_dim = jnp.square(head["mean"] - target)
    else:
      log_std = head["log_std"]
      z = (target - head["mean"]) * jnp.exp(-log_std)
      per_dim = 0.5 * jnp.square(z) + log_std + 0.5 * math.log(2 * math.pi)
    total = jnp.sum(per_dim, axis=-1)
    for k in self.discrete_keys:
      label = jnp.argmax(jnp.asarray(actions[k]), axis=-1)
      total = total + optax.softmax_cross_entropy_with_integer_labels(
          head["logits"][k].astype(jnp.float32), label)
    return total / self.num_terms


  def training_outputs(self, head: Mapping[str, jax.Array], actions: Mapping[str, jax.Array],
                       labels: jax.Array, tokenizer) -> dict[str, jax.Array]:
    """The network-output dict of a continuous model (TransformerNetwork's contract).

    ``head``: head outputs over [B, T]; ``labels``: RT-1 tokens of ``actions``;
    ``tokenizer``: the RT-1 tokenizer that tokenizes the prediction, so token-accuracy metrics
    compare with the token models.
    """
    predicted = self.decode(head)
    return {
        "action_loss": self.loss(head, actions),
        "actions": jax.tree_util.tree_map(lambda x: x[:, -1], predicted),
        "action_mean": head["mean"],
        "action_labels": labels,
        "predicted_tokens": tokenizer.tokenize(predicted),
    }


class ContinuousActionHead(nn.Module):
  """Features [..., F] -> ``{"mean": [..., float_dims], "logits": {key: [..., classes]}}``,
  plus ``"log_std"`` (clipped to ``LOG_STD_RANGE``) for the Gaussian loss.

  Attributes:
    float_dims: number of float action dimensions.
    num_classes: discrete key -> number of classes.
    gaussian: also predict a per-dimension log standard deviation.
    dtype: computation dtype; outputs are float32.
  """

  float_dims: int
  num_classes: Mapping[str, int]
  gaussian: bool = False
  dtype: jnp.dtype | None = None

  @nn.compact
  def __call__(self, features: jax.Array) -> dict:
    dense = lambda n, name: nn.Dense(n, dtype=self.dtype, name=name)
    out = {"mean": dense(self.float_dims, "mean")(features).astype(jnp.float32),
           "logits": {k: dense(n, f"logits_{k}")(features).astype(jnp.float32)
                      for k, n in self.num_classes.items()}}
    if self.gaussian:
      out["log_std"] = jnp.clip(dense(self.float_dims, "log_std")(features).astype(jnp.float32),
                                *LOG_STD_RANGE)
    return out

  @classmethod
  def for_actions(cls, codec: ContinuousActions, dtype=None, name: str | None = None
                  ) -> "ContinuousActionHead":
    """The head matching ``codec`` (its float dims, classes and loss type)."""
    return cls(codec.float_dims, dict(codec.num_classes), codec.loss_type == "gaussian",
               dtype=dtype, name=name)
