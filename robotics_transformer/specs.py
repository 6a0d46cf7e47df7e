"""Array specs, the specs of the released RT-1 checkpoints, and the data contracts between
modules.

A tiny stand-in for TF-Agents' ``tensor_spec.BoundedTensorSpec`` / ``TensorSpec``: a shape, a
dtype and (for bounded specs) element-wise minimum and maximum. The released values are read
from ``rt1main_policy_specs.pbtxt`` (see ``shared/reference/checkpoints``).

Contracts (what one module hands another), each with its checks and its dummy/random values
derived from the spec rather than written out again:

* the observation the network reads (``rt1_observation_spec``; ``EMBEDDING_SIZE``, the
  instruction embedding's width), checked by ``check_observation``;
* the training batch (``Batch``, ``batch_spec``, ``check_batch``): the data pipeline's output,
  the train step's input;
* the policy interface ``PolicyFn`` (simulator <-> model).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, TypedDict

import numpy as np

# Width of ``natural_language_embedding``: the Universal Sentence Encoder's output, which the
# released model reads and every dataset and simulator instruction carries.
EMBEDDING_SIZE = 512

Observation = Mapping[str, Any]  # key -> array [B, ...] (``rt1_observation_spec``)
Actions = dict[str, Any]  # key -> array [B, ...] (``rt1_action_spec``)
# The policy interface (simulator <-> model), over a batch of B worlds:
# ``policy_fn(policy_state, observation, rng) -> (actions, policy_state)``.
PolicyFn = Callable[[Any, Observation, Any], tuple[Actions, Any]]


@dataclasses.dataclass(frozen=True)
class ArraySpec:
  """Shape and dtype of one array (TF-Agents ``TensorSpec``); a None dim is any size."""

  shape: tuple[int | None, ...]
  dtype: np.dtype
  name: str = ""

  def __post_init__(self):
    object.__setattr__(self, "shape", tuple(None if d is None else int(d) for d in self.shape))
    object.__setattr__(self, "dtype", np.dtype(self.dtype))

  def matches_shape(self, trailing: tuple[int, ...]) -> bool:
    """Whether ``trailing`` (a shape without leading dims) is the spec's shape."""
    return len(trailing) == len(self.shape) and all(
        want is None or want == got for want, got in zip(self.shape, trailing))

  def matches_dtype(self, dtype: Any) -> bool:
    """Same kind (any float matches a float spec); an integer spec needs its exact dtype."""
    got = np.dtype(dtype)
    if self.dtype.kind in "fc":
      return got.kind in "fc"
    return got == self.dtype if self.dtype.kind in "iu" else got.kind == self.dtype.kind

  def check(self, value: Any, *, where: str = "") -> None:
    """Raises ValueError when ``value``'s trailing dims or dtype kind differ from the spec."""
    shape = _shape(value)
    label = where or self.name or "array"
    if len(shape) < len(self.shape) or not self.matches_shape(
        shape[len(shape) - len(self.shape):]):
      raise ValueError(
          f"{label}: expected trailing shape {self.shape}, got shape {shape}")
    got = _dtype(value)
    if got.kind != self.dtype.kind and not (
        got.kind in "fc" and self.dtype.kind in "fc"):
      raise ValueError(f"{label}: expected dtype {self.dtype}, got {got}")


@dataclasses.dataclass(frozen=True)
class BoundedArraySpec(ArraySpec):
  """An ArraySpec with inclusive element-wise bounds (TF-Agents ``BoundedTensorSpec``)."""

  minimum: Any = None
  maximum: Any = None

  def __post_init__(self):
    super().__post_init__()
    if self.minimum is None or self.maximum is None:
      raise ValueError(f"BoundedArraySpec {self.name!r} needs both minimum and maximum")
    lo = np.broadcast_to(np.asarray(self.minimum, self.dtype), self.shape)
    hi = np.broadcast_to(np.asarray(self.maximum, self.dtype), self.shape)
    if np.any(lo > hi):
      raise ValueError(f"BoundedArraySpec {self.name!r}: minimum {lo} exceeds maximum {hi}")
    object.__setattr__(self, "minimum", lo)
    object.__setattr__(self, "maximum", hi)

  @property
  def is_discrete(self) -> bool:
    """True for integer specs (RT-1: one-hot vectors whose argmax is the token)."""
    return self.dtype.kind in "iu"


def _f32(x: float) -> np.float32:
  return np.float32(x)


# The order in which the released model emits its 11 action tokens.
RT1_ACTION_ORDER: tuple[str, ...] = (
    "terminate_episode",
    "world_vector",
    "rotation_delta",
    "gripper_closedness_action",
    "base_displacement_vertical_rotation",
    "base_displacement_vector",
)


def rt1_action_spec() -> dict[str, BoundedArraySpec]:
  """The action spec of the released ``rt1main`` policy (``policy_specs.pbtxt``)."""
  return {
      "world_vector": BoundedArraySpec((3,), np.float32, "world_vector", -1.0, 1.0),
      "rotation_delta": BoundedArraySpec(
          (3,), np.float32, "rotation_delta", _f32(-math.pi / 2), _f32(math.pi / 2)),
      "gripper_closedness_action": BoundedArraySpec(
          (1,), np.float32, "gripper_closedness_action", -1.0, 1.0),
      "base_displacement_vertical_rotation": BoundedArraySpec(
          (1,), np.float32, "base_displacement_vertical_rotation",
          _f32(-math.pi), _f32(math.pi)),
      "base_displacement_vector": BoundedArraySpec(
          (2,), np.float32, "base_displacement_vector", -1.0, 1.0),
      # One-hot over (terminate, continue, third mode); bounds of each entry are [0, 1].
      "terminate_episode": BoundedArraySpec((3,), np.int32, "terminate_episode", 0, 1),
  }


def rt1_observation_spec(image_height: int | None = 256, image_width: int | None = 320,
                         embedding_size: int | None = EMBEDDING_SIZE) -> dict[str, ArraySpec]:
  """Observation keys the network reads (the released spec lists more robot-state keys):
  ``image`` uint8 [H, W, 3] and ``natural_language_embedding`` float32 [D] per frame (None:
  any size)."""
  return {
      "image": ArraySpec((image_height, image_width, 3), np.uint8, "image"),
      "natural_language_embedding": ArraySpec(
          (embedding_size,), np.float32, "natural_language_embedding"),
  }


class Batch(TypedDict):
  """A training batch (the data pipeline's output, the train step's input): B windows of T
  frames (``batch_spec``, ``check_batch``).

  Attributes:
    observation: ``rt1_observation_spec``'s keys, [B, T, ...] (``image`` uint8
      [B, T, H, W, 3], ``natural_language_embedding`` float32 [B, T, 512]).
    action: the action spec's keys, [B, T, ...] (``terminate_episode`` int32 one-hot).
    pad_mask: bool [B, T], False for frames padded before the episode start.
    loss_mask: float32 [B], 0 for windows that end on the episode's final step.
  """

  observation: dict[str, Any]
  action: dict[str, Any]
  pad_mask: Any
  loss_mask: Any


# Leading dims of each part of a Batch: [B, T] per frame, [B] per window.
BATCH_LEADING_DIMS = {"observation": 2, "action": 2, "pad_mask": 2, "loss_mask": 1}


def batch_spec(observation_spec: Mapping[str, ArraySpec],
               action_spec: Mapping[str, ArraySpec]) -> dict[str, Any]:
  """The per-frame (per-window for ``loss_mask``) specs of a ``Batch``'s parts."""
  return {"observation": dict(observation_spec), "action": dict(action_spec),
          "pad_mask": ArraySpec((), np.bool_, "pad_mask"),
          "loss_mask": ArraySpec((), np.float32, "loss_mask")}


def _shape(value: Any) -> tuple[int, ...]:
  """The shape of an array, a traced array (without converting it) or a nested list."""
  return tuple(value.shape) if hasattr(value, "shape") else tuple(np.shape(value))


def _dtype(value: Any) -> np.dtype:
  return np.dtype(value.dtype) if hasattr(value, "dtype") else np.asarray(value).dtype


def _describe(leading: tuple[int, ...] | int, shape: tuple[int | None, ...]) -> str:
  """"[B, T, *, *, 3]"-style text: known leading dims as numbers, else B/T; None dims as *."""
  if isinstance(leading, int):
    leading = ("B", "T", "N")[:leading] if leading <= 3 else (f"N{i}" for i in range(leading))
  dims = [str(d) for d in leading] + ["*" if d is None else str(d) for d in shape]
  return "[" + ", ".join(dims) + "]"


def check_arrays(values: Mapping[str, Any], spec: Mapping[str, ArraySpec], leading_ndim: int,
                 *, where: str, leading: tuple[int, ...] | None = None,
                 check_dtypes: bool = True, hints: Mapping[str, str] | None = None
                 ) -> tuple[int, ...] | None:
  """Checks that ``values`` holds every key of ``spec``, each an array of ``leading_ndim``
  leading dims (the same for every key, and ``leading`` when given) followed by the key's
  spec shape (None dims: any size), with the spec's dtype when ``check_dtypes``. Other keys
  are allowed.

  Raises KeyError naming a missing key, ValueError naming the key, the shape or dtype
  expected (with ``hints[key]`` appended) and the one found. Returns the leading shape
  (None for an empty spec).
  """
  for key in spec:
    if key not in values:
      raise KeyError(f"{where} is missing {key!r}; got keys {sorted(values)}")
  hints = hints or {}
  for key, key_spec in spec.items():
    value = values[key]
    shape = _shape(value)
    ok = len(shape) == leading_ndim + len(key_spec.shape) and key_spec.matches_shape(
        shape[leading_ndim:]) and (leading is None or shape[:leading_ndim] == leading)
    if not ok:
      raise ValueError(f"{where}[{key!r}]: expected "
                       f"{_describe(leading_ndim if leading is None else leading, key_spec.shape)}"
                       f"{hints.get(key, '')}, got {shape}")
    leading = shape[:leading_ndim]
    dtype = _dtype(value)
    if check_dtypes and not key_spec.matches_dtype(dtype):
      raise ValueError(f"{where}[{key!r}]: expected {key_spec.dtype}, got {dtype}")
  return leading


def check_observation(observation: Observation, spec: Mapping[str, ArraySpec],
                      leading_ndim: int, *, where: str = "observation",
                      check_dtypes: bool = True, hints: Mapping[str, str] | None = None
                      ) -> tuple[int, ...]:
  """``check_arrays`` for an observation of ``spec`` (``rt1_observation_spec``) with
  ``leading_ndim`` leading dims ([B]: a control step, [B, T]: windows); returns them."""
  return check_arrays(observation, spec, leading_ndim, where=where, check_dtypes=check_dtypes,
                      hints=hints)


def check_batch(batch: Mapping[str, Any], observation_spec: Mapping[str, ArraySpec],
                action_spec: Mapping[str, ArraySpec]) -> tuple[int, int]:
  """Checks a ``Batch`` against ``batch_spec(observation_spec, action_spec)``: every part
  present, [B, T] leading dims shared by the per-frame parts and B by ``loss_mask``, and each
  array's spec shape and dtype. Returns (B, T); raises KeyError/ValueError naming the field."""
  parts = batch_spec(observation_spec, action_spec)
  for part in parts:
    if part not in batch:
      raise KeyError(f"batch is missing {part!r}; got keys {sorted(batch)}")
  b_t = check_arrays(batch["observation"], parts["observation"], 2, where="batch['observation']")
  check_arrays(batch["action"], parts["action"], 2, where="batch['action']", leading=b_t)
  check_arrays(batch, {"pad_mask": parts["pad_mask"]}, 2, where="batch", leading=b_t)
  check_arrays(batch, {"loss_mask": parts["loss_mask"]}, 1, where="batch", leading=b_t[:1])
  return b_t


def zero_values(spec: Mapping[str, ArraySpec], leading: tuple[int, ...]) -> dict[str, np.ndarray]:
  """Zeros of every key of ``spec`` (no None dims), shape ``leading`` + the key's shape."""
  return {key: np.zeros(tuple(leading) + s.shape, s.dtype) for key, s in spec.items()}


def random_values(spec: Mapping[str, ArraySpec], leading: tuple[int, ...],
                  rng: np.random.Generator) -> dict[str, np.ndarray]:
  """Random values of every key of ``spec`` (no None dims), shape ``leading`` + the key's
  shape, drawn from ``rng`` in the spec's key order: uint8 uniform over 0..255, floats standard
  normal (cast to the spec's dtype)."""
  out = {}
  for key, s in spec.items():
    shape = tuple(leading) + s.shape
    if s.dtype == np.uint8:
      out[key] = rng.integers(0, 256, shape, dtype=np.uint8)
    elif s.dtype.kind == "f":
      out[key] = rng.normal(size=shape).astype(s.dtype)
    else:
      raise ValueError(f"random_values: {key!r} has dtype {s.dtype}; expected uint8 or float")
  return out


def num_action_tokens(action_spec: Mapping[str, BoundedArraySpec]) -> int:
  """Tokens one action takes: one per discrete key, one per float dimension."""
  return sum(1 if s.is_discrete else s.shape[0] for s in action_spec.values())
