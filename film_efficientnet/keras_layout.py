"""Keras' EfficientNet layers and weights -> this project's ``EfficientNet`` variables.

Shared by the two converters that read Keras-built EfficientNets: ``convert_keras`` (ImageNet
``.h5`` files, layers found by name) and ``robotics_transformer.checkpoints.tf_mapping`` (the
released RT-1 TF checkpoints, layers found by the functional model's ``layer_with_weights-N``
number). Original counterpart: the layer creation order of ``keras.applications.efficientnet``
and of RT-1's ``film_efficientnet/film_efficientnet_encoder.py`` (which adds a
``FilmConditioning`` layer after every block).

Weighted layers in creation order (the ``layer_with_weights-N`` numbering): ``normalization``,
``stem_conv``, ``stem_bn``; per block ``expand_conv``, ``expand_bn`` (blocks with
``expand_ratio != 1``), ``dwconv``, ``bn``, ``se_reduce``, ``se_expand``, ``project_conv``,
``project_bn``, then the block's FiLM layer (RT-1 only); finally ``top_conv``, ``top_bn``.

Layout changes (Keras -> Flax):

* depthwise kernels (k, k, C, 1) -> (k, k, 1, C);
* BatchNorm gamma/beta -> ``params`` scale/bias, moving_mean/moving_variance -> ``batch_stats``
  mean/var;
* Normalization mean/variance -> ``batch_stats`` ``normalization_mean``/
  ``normalization_variance``; ``count`` is dropped. The Flax module holds the *effective*
  variance. Keras' ImageNet models (and RT-1, always) divide once more by ``sqrt(std)`` with a
  ``Rescaling`` layer after the Normalization, where their "variance" holds the ImageNet std; a
  model with that rescaling converts with ``variance_eff = variance * std`` (``fold_rescaling``),
  one without it (``weights=None``) copies the variance as is.

Applying a mapping (source name -> ``Target``, or None for a variable the model drops) is shared
by every converter: ``check_mapping`` compares the source's names and shapes with the mapping
and with the model's before any value is read, reporting every problem at once
(``MappingError``); ``assemble`` then builds the variables.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable, Iterable, Mapping

import numpy as np
from tqdm import tqdm

from robotics_transformer.film_efficientnet.film_efficientnet_encoder import (
    IMAGENET_STDDEV_RGB, block_layout)


class Layout(enum.Enum):
  """How a Keras weight becomes a Flax leaf."""

  COPY = "copy"
  DEPTHWISE = "depthwise"            # (k, k, C, 1) -> (k, k, 1, C)
  STEM_VARIANCE = "stem_variance"    # variance * IMAGENET_STDDEV_RGB (folded rescaling)

  def shape(self, keras_shape: tuple[int, ...]) -> tuple[int, ...]:
    """The Flax shape of a Keras weight of shape ``keras_shape``."""
    keras_shape = tuple(keras_shape)
    if self is Layout.DEPTHWISE:
      if len(keras_shape) != 4 or keras_shape[3] != 1:
        raise ValueError(f"depthwise kernel must be (k, k, C, 1), got {keras_shape}")
      return keras_shape[:2] + (1, keras_shape[2])
    return keras_shape

  def apply(self, value: np.ndarray) -> np.ndarray:
    """The Flax value of a Keras weight."""
    value = np.asarray(value)
    self.shape(value.shape)  # Validates.
    if self is Layout.DEPTHWISE:
      return np.ascontiguousarray(np.transpose(value, (0, 1, 3, 2)))
    if self is Layout.STEM_VARIANCE:
      return (value * np.asarray(IMAGENET_STDDEV_RGB, value.dtype)).astype(value.dtype)
    return value


@dataclasses.dataclass(frozen=True)
class Target:
  """Where one Keras weight goes: ``variables[collection][path]`` after ``layout``."""

  collection: str
  path: tuple[str, ...]
  layout: Layout = Layout.COPY


@dataclasses.dataclass(frozen=True)
class KerasLayer:
  """One weighted Keras layer of the EfficientNet and its Flax module path."""

  keras_name: str                # "stem_conv", "block1a_dwconv", "block1a_film", ...
  kind: str                      # a key of _WEIGHTS
  flax_path: tuple[str, ...]     # module path inside ``EfficientNet``; () for the stem

  def weights(self, fold_rescaling: bool) -> dict[str, Target | None]:
    """Keras weight name (``kernel``, ``moving_mean``, ...) -> Target (None: dropped)."""
    out = {}
    for name, spec in _WEIGHTS[self.kind].items():
      if spec is None:
        out[name] = None
        continue
      collection, leaf, layout = spec
      if layout is Layout.STEM_VARIANCE and not fold_rescaling:
        layout = Layout.COPY
      out[name] = Target(collection, self.flax_path + leaf, layout)
    return out


def _bn() -> dict:
  return {"gamma": ("params", ("scale",), Layout.COPY),
          "beta": ("params", ("bias",), Layout.COPY),
          "moving_mean": ("batch_stats", ("mean",), Layout.COPY),
          "moving_variance": ("batch_stats", ("var",), Layout.COPY)}


def _dense(prefix: str) -> dict:
  return {f"{prefix}/kernel": ("params", (prefix.lstrip("_"), "kernel"), Layout.COPY),
          f"{prefix}/bias": ("params", (prefix.lstrip("_"), "bias"), Layout.COPY)}


# kind -> Keras weight name -> (collection, leaf path, layout), or None for a dropped weight.
_WEIGHTS: dict[str, dict[str, tuple[str, tuple[str, ...], Layout] | None]] = {
    "normalization": {
        "mean": ("batch_stats", ("normalization_mean",), Layout.COPY),
        "variance": ("batch_stats", ("normalization_variance",), Layout.STEM_VARIANCE),
        "count": None,
    },
    "conv": {"kernel": ("params", ("kernel",), Layout.COPY)},
    "conv_bias": {"kernel": ("params", ("kernel",), Layout.COPY),
                  "bias": ("params", ("bias",), Layout.COPY)},
    "depthwise": {"depthwise_kernel": ("params", ("kernel",), Layout.DEPTHWISE)},
    "bn": _bn(),
    "film": {**_dense("_projection_add"), **_dense("_projection_mult")},
}


def keras_layers(width_coefficient: float, depth_coefficient: float,
                 include_film: bool) -> list[KerasLayer]:
  """The EfficientNet's weighted Keras layers in creation order (see the module docstring)."""
  layers = [KerasLayer("normalization", "normalization", ()),
            KerasLayer("stem_conv", "conv", ("stem_conv",)),
            KerasLayer("stem_bn", "bn", ("stem_bn",))]
  for spec in block_layout(width_coefficient, depth_coefficient):
    n = spec.name

    def sub(suffix: str, kind: str, n: str = n) -> KerasLayer:
      return KerasLayer(f"{n}_{suffix}", kind, (n, suffix))

    if spec.expand_ratio != 1:
      layers += [sub("expand_conv", "conv"), sub("expand_bn", "bn")]
    layers += [sub("dwconv", "depthwise"), sub("bn", "bn")]
    if 0 < spec.se_ratio <= 1:
      layers += [sub("se_reduce", "conv_bias"), sub("se_expand", "conv_bias")]
    layers += [sub("project_conv", "conv"), sub("project_bn", "bn")]
    if include_film:
      layers.append(KerasLayer(f"{n}_film", "film", (f"{n}_film",)))
  layers += [KerasLayer("top_conv", "conv", ("top_conv",)),
             KerasLayer("top_bn", "bn", ("top_bn",))]
  return layers


def set_leaf(tree: dict, target: Target, value: np.ndarray) -> None:
  """``tree[target.collection][*target.path] = target.layout.apply(value)``."""
  node = tree.setdefault(target.collection, {})
  for key in target.path[:-1]:
    node = node.setdefault(key, {})
  if target.path[-1] in node:
    raise ValueError(f"{target.collection}/{'/'.join(target.path)} is written twice")
  node[target.path[-1]] = target.layout.apply(value)


def flat_leaves(tree: Mapping) -> dict[str, tuple[int, ...]]:
  """``"collection/a/b" -> shape`` for every leaf of a nested variables dict."""
  out = {}

  def visit(node, prefix):
    for key, value in node.items():
      name = f"{prefix}/{key}" if prefix else str(key)
      if isinstance(value, Mapping):
        visit(value, name)
      else:
        out[name] = tuple(value.shape)

  visit(tree, "")
  return out


_MAX_LISTED = 25


class MappingError(ValueError):
  """A source checkpoint does not match the model: unmapped, missing or mis-shaped variables.

  Attributes hold the full lists: ``unmapped`` (source names the mapping does not know),
  ``missing`` (mapped names absent from the source), ``mismatched`` (name -> message) and
  ``uncovered`` (model variables no source variable fills).
  """

  def __init__(self, origin: str, unmapped: list[str], missing: list[str],
               mismatched: dict[str, str], uncovered: list[str]):
    self.unmapped, self.missing = unmapped, missing
    self.mismatched, self.uncovered = mismatched, uncovered
    parts = [f"{origin} does not match the model:"]
    for title, items in (("unmapped source variables", unmapped),
                         ("variables missing from the source", missing),
                         ("shape/dtype mismatches", [f"{k}: {v}" for k, v in mismatched.items()]),
                         ("model variables without a source", uncovered)):
      if items:
        parts.append(f"  {len(items)} {title}:")
        parts += [f"    {item}" for item in items[:_MAX_LISTED]]
        if len(items) > _MAX_LISTED:
          parts.append(f"    ... and {len(items) - _MAX_LISTED} more")
    super().__init__("\n".join(parts))


def target_key(target: Target) -> str:
  return "/".join((target.collection,) + target.path)


def check_mapping(origin: str, source_shapes: Mapping[str, tuple],
                  mapping: Mapping[str, Target | None], expected: Mapping[str, tuple],
                  source_dtypes: Mapping[str, str] | None = None,
                  float_dtypes: Iterable[str] = ("float32",)) -> None:
  """Raises ``MappingError`` unless the source, the mapping and the model agree.

  Args:
    origin: what the source is (for the message), e.g. the checkpoint path.
    source_shapes: source variable name -> shape (already without ignored variables).
    mapping: source name -> Target, or None for a known variable the model drops.
    expected: model leaf key (``"params/a/b"``) -> shape (``expected_variable_shapes``).
    source_dtypes: source name -> dtype name, checked for mapped variables when given.
    float_dtypes: dtypes accepted for mapped variables.
  """
  float_dtypes = tuple(float_dtypes)
  unmapped = sorted(n for n in source_shapes if n not in mapping)
  missing = sorted(n for n in mapping if n not in source_shapes)
  mismatched, covered = {}, set()
  for name in sorted(set(mapping) & set(source_shapes)):
    target = mapping[name]
    if target is None:
      continue
    key = target_key(target)
    covered.add(key)
    got = tuple(source_shapes[name])
    if key not in expected:
      mismatched[name] = f"maps to {key}, which the model does not have"
      continue
    try:
      flax_shape = target.layout.shape(got)
    except ValueError as e:
      mismatched[name] = f"shape {got}: {e}"
      continue
    if flax_shape != tuple(expected[key]):
      mismatched[name] = (f"shape {got} (as {key}: {flax_shape}), the model expects "
                          f"{tuple(expected[key])}")
    elif source_dtypes is not None and str(source_dtypes[name]) not in float_dtypes:
      mismatched[name] = f"dtype {source_dtypes[name]}, expected one of {float_dtypes}"
  uncovered = sorted(k for k in expected if k not in covered)
  if missing:  # Model leaves of missing variables are reported once, as missing.
    missing_keys = {target_key(mapping[n]) for n in missing if mapping[n] is not None}
    uncovered = [k for k in uncovered if k not in missing_keys]
  if unmapped or missing or mismatched or uncovered:
    raise MappingError(origin, unmapped, missing, mismatched, uncovered)


def assemble(mapping: Mapping[str, Target | None], read: Callable[[str], np.ndarray],
             description: str = "converting") -> dict:
  """``{"params": ..., "batch_stats": ...}`` from ``read(name)`` of every mapped variable,
  after each target's layout change (float32)."""
  variables: dict = {}
  names = [n for n, t in mapping.items() if t is not None]
  for name in tqdm(names, desc=description, unit="var", leave=False):
    value = np.asarray(read(name))
    set_leaf(variables, mapping[name], value.astype(np.float32, copy=False))
  return variables
