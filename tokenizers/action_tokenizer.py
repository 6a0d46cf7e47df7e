"""Action dict <-> integer tokens (original: ``tokenizers/action_tokenizer.py``,
``RT1ActionTokenizer``).

Float dimensions are clipped to the spec's bounds and discretised into ``vocab_size`` bins with a
truncating cast, ``token = int32((a - min) / (max - min) * (vocab_size - 1))``, so only
``a == max`` reaches ``vocab_size - 1``. Discrete (int32) dimensions are one-hot vectors whose
argmax is the token; on detokenize a token that names no class becomes class 0.

Float decoding (``float_decoding``): the original returns the lower edge of a token's bin,
``token / (vocab_size - 1) * (max - min) + min`` (``"bin_lower_edge"``), so a round trip loses
half a bin on average and the "no motion" token 127 decodes to -0.0039 of the range, a drift
that adds up over closed-loop steps. ``"bin_centre"`` returns the bin's centre,
``(token + 0.5) / (vocab_size - 1) * (max - min) + min`` clipped to ``[min, max]`` (the top
token ``vocab_size - 1`` holds only ``a == max``), so token 127 of [-1, 1] decodes to 0.0.
Tokenize is the same under both rules.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from robotics_transformer.specs import BoundedArraySpec

Array = jax.Array

# The original rule (official checkpoints, parity) and the drift-free one.
FLOAT_DECODINGS = ("bin_lower_edge", "bin_centre")


def _is_concrete(x) -> bool:
  return not isinstance(x, jax.core.Tracer)


class RT1ActionTokenizer:
  """Tokenizes RT-1 action dicts into ``tokens_per_action`` int32 tokens.

  Args:
    action_spec: key -> rank-1 ``BoundedArraySpec``.
    vocab_size: number of bins per float dimension (256 in the released model).
    action_order: the order of keys in the token sequence; defaults to the spec's key order.
      Must name every key of the spec exactly once.
    float_decoding: how detokenize maps a float token back, one of ``FLOAT_DECODINGS``
      (module docstring; the original's ``"bin_lower_edge"`` by default).
  """

  def __init__(self, action_spec: Mapping[str, BoundedArraySpec], vocab_size: int,
               action_order: Sequence[str] | None = None,
               float_decoding: str = "bin_lower_edge"):
    if vocab_size < 2:
      raise ValueError(f"vocab_size must be >= 2, got {vocab_size}")
    if float_decoding not in FLOAT_DECODINGS:
      raise ValueError(f"float_decoding: expected one of {FLOAT_DECODINGS}, got "
                       f"{float_decoding!r}")
    self._float_decoding = float_decoding
    self._action_spec = dict(action_spec)
    self._vocab_size = int(vocab_size)
    order = tuple(action_order) if action_order is not None else tuple(self._action_spec)
    unknown = [k for k in order if k not in self._action_spec]
    if unknown:
      raise ValueError(
          f"action_order names {unknown}, not in action_spec keys {sorted(self._action_spec)}")
    missing = [k for k in self._action_spec if k not in order]
    if missing or len(set(order)) != len(order):
      raise ValueError(
          f"action_order must name every action_spec key exactly once; missing {missing}, "
          f"got {list(order)}")
    for key in order:
      spec = self._action_spec[key]
      if len(spec.shape) != 1:
        raise ValueError(f"action_spec[{key!r}] must be rank 1, got shape {spec.shape}")
      if spec.is_discrete and spec.shape[0] > vocab_size:
        raise ValueError(
            f"action_spec[{key!r}] has {spec.shape[0]} classes, more than vocab_size "
            f"{vocab_size}")
    self._action_order = order

  @property
  def action_order(self) -> tuple[str, ...]:
    return self._action_order

  @property
  def action_spec(self) -> dict[str, BoundedArraySpec]:
    return dict(self._action_spec)

  @property
  def float_decoding(self) -> str:
    return self._float_decoding

  @property
  def vocab_size(self) -> int:
    return self._vocab_size

  @property
  def tokens_per_action(self) -> int:
    return sum(1 if self._action_spec[k].is_discrete else self._action_spec[k].shape[0]
               for k in self._action_order)

  def token_slices(self) -> dict[str, slice]:
    """key -> slice of the token axis that holds that key's tokens."""
    slices, start = {}, 0
    for key in self._action_order:
      spec = self._action_spec[key]
      n = 1 if spec.is_discrete else spec.shape[0]
      slices[key] = slice(start, start + n)
      start += n
    return slices

  def _check_input(self, key: str, value) -> None:
    spec = self._action_spec[key]
    shape = tuple(np.shape(value))
    if len(shape) < 1 or shape[-1] != spec.shape[0]:
      raise ValueError(
          f"action[{key!r}]: expected shape [..., {spec.shape[0]}], got {shape}")
    if not _is_concrete(value):
      return
    v = np.asarray(value)
    if spec.is_discrete:
      sums = v.sum(axis=-1)
      if not np.all(sums == 1):
        raise ValueError(
            f"action[{key!r}] must be one-hot (each vector sums to 1); got sums "
            f"{np.unique(sums).tolist()}")
    elif not np.all(np.isfinite(v)):
      raise ValueError(f"action[{key!r}] contains NaN or Inf: {v[~np.isfinite(v)][:5]}")

  def tokenize(self, action: Mapping[str, Array]) -> Array:
    """action dict ([..., dim] per key) -> int32 tokens [..., tokens_per_action].

    Checks (when the inputs are concrete, i.e. outside ``jit``): every key present, trailing
    dimension as in the spec, one-hot vectors summing to 1, no NaN/Inf.
    """
    missing = [k for k in self._action_order if k not in action]
    if missing:
      raise KeyError(f"action is missing keys {missing}; got keys {sorted(action)}")
    tokens = []
    for key in self._action_order:
      spec = self._action_spec[key]
      value = action[key]
      self._check_input(key, value)
      if spec.is_discrete:
        token = jnp.argmax(jnp.asarray(value), axis=-1).astype(jnp.int32)[..., None]
      else:
        lo = jnp.asarray(spec.minimum, jnp.float32)
        hi = jnp.asarray(spec.maximum, jnp.float32)
        a = jnp.clip(jnp.asarray(value, jnp.float32), lo, hi)
        token = ((a - lo) / (hi - lo) * jnp.float32(self._vocab_size - 1)).astype(jnp.int32)
      tokens.append(token)
    return jnp.concatenate(tokens, axis=-1)

  def detokenize(self, action_tokens: Array) -> dict[str, Array]:
    """int tokens [..., tokens_per_action] -> action dict.

    Float keys: ``token / (vocab_size - 1) * (max - min) + min`` (``"bin_lower_edge"``) or the
    bin centre, ``token + 0.5`` in place of ``token`` and clipped to the bounds
    (``"bin_centre"``). Discrete keys: one-hot int32 of the token, with tokens outside
    [0, num_classes) mapped to class 0.
    """
    action_tokens = jnp.asarray(action_tokens)
    if action_tokens.ndim < 1 or action_tokens.shape[-1] != self.tokens_per_action:
      raise ValueError(
          f"action_tokens: expected shape [..., {self.tokens_per_action}], got "
          f"{action_tokens.shape}")
    action = {}
    for key, sl in self.token_slices().items():
      spec = self._action_spec[key]
      tok = action_tokens[..., sl]
      if spec.is_discrete:
        num_classes = spec.shape[0]
        cls = tok[..., 0]
        cls = jnp.where((cls >= num_classes) | (cls < 0), 0, cls)
        action[key] = jax.nn.one_hot(cls, num_classes, dtype=jnp.int32)
      else:
        lo = jnp.asarray(spec.minimum, jnp.float32)
        hi = jnp.asarray(spec.maximum, jnp.float32)
        level = tok.astype(jnp.float32)
        if self._float_decoding == "bin_centre":
          level = level + jnp.float32(0.5)
        value = level / jnp.float32(self._vocab_size - 1) * (hi - lo) + lo
        action[key] = jnp.clip(value, lo, hi) if self._float_decoding == "bin_centre" else value
    return action
