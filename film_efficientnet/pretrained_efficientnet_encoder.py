"""RT-1's image encoder: resize, FiLM-EfficientNet, 1x1 conv to 512, final FiLM (original:
``film_efficientnet/pretrained_efficientnet_encoder.py``, ``EfficientNetEncoder``)."""

from __future__ import annotations

from typing import Any

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from robotics_transformer.film_efficientnet import backend_choice
from robotics_transformer.film_efficientnet.film_conditioning_layer import FilmConditioning
from robotics_transformer.film_efficientnet.film_efficientnet_encoder import (
    BN_MOMENTUM, VARIANTS, EfficientNet)


def _two_taps(size_in: int, size_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Per output index along one axis: the two input indices it interpolates and the weight of
  the second, with half-pixel centres and edges clamped, in float32 as TF2's bilinear kernel
  computes them (in float64 the weights differ by up to ~1e-5 at 300-pixel coordinates)."""
  f32 = np.float32
  scale = f32(size_in) / f32(size_out)
  source = (np.arange(size_out, dtype=f32) + f32(0.5)) * scale - f32(0.5)
  source = np.clip(source, f32(0), f32(size_in - 1))
  low = np.floor(source)
  high = np.minimum(low + 1, size_in - 1)
  return low.astype(np.int32), high.astype(np.int32), (source - low).astype(f32)


RESIZE_IMPLEMENTATIONS = ("auto", "gather", "matmul")


def _resize_axis(x: jax.Array, axis: int, size: int, implementation: str) -> jax.Array:
  """``x`` resized to ``size`` along ``axis`` (``x.ndim - 3`` or ``x.ndim - 2``): two gathers
  and a weighted sum, or one matmul with the [size, x.shape[axis]] matrix of the same taps;
  an axis already of that size is returned as it is (TF's taps there are the identity)."""
  if x.shape[axis] == size:
    return x
  low, high, weight = _two_taps(x.shape[axis], size)
  if implementation == "gather":
    shape = [1] * x.ndim
    shape[axis] = size
    weight = jnp.asarray(weight.reshape(shape), x.dtype)
    a, b = jnp.take(x, low, axis=axis), jnp.take(x, high, axis=axis)
    return a + (b - a) * weight
  matrix = np.zeros((size, x.shape[axis]), np.float32)
  rows = np.arange(size)
  np.add.at(matrix, (rows, low), np.float32(1) - weight)
  np.add.at(matrix, (rows, high), weight)
  spec = "oh,...hwc->...owc" if axis == x.ndim - 3 else "ow,...hwc->...hoc"
  return jnp.einsum(spec, jnp.asarray(matrix, x.dtype), x,
                    precision=jax.lax.Precision.HIGHEST)


def resolve_resize_implementation(implementation: str) -> str:
  """``implementation`` with "auto" replaced by this backend's choice (``resize_bilinear``)."""
  return backend_choice.resolve("resize implementation", implementation, RESIZE_IMPLEMENTATIONS,
                                on_cpu="gather", elsewhere="matmul")


def resize_bilinear(images: jax.Array, height: int, width: int,
                    implementation: str = "auto") -> jax.Array:
  """Bilinear resize of [..., H, W, C] with half-pixel centres and no anti-aliasing, as TF2's
  ``tf.image.resize(..., method="bilinear")``: separable, two input pixels per output pixel and
  axis, with TF's float32 coordinates and weights.

  ``implementation`` is how each axis is computed, the same arithmetic up to float rounding:
  "gather" takes the two pixels and forms ``a + (b - a) * w`` (TF's kernel formula); "matmul"
  multiplies by the dense interpolation matrix of the same weights at the highest precision,
  as ``jax.image.resize`` does. "auto" (the default) takes "gather" on the CPU backend and
  "matmul" elsewhere: on this project's 2-core CPU the gathers resized 32 frames 256 x 320 ->
  300 x 300 7.7x faster than ``jax.image.resize``, while on an H100 the bfloat16 policy step at
  batch 256 took 39.79 ms with the gathers and 37.22 ms with ``jax.image.resize``'s matmuls
  (``benchmarks/results/policy_profile_h100.md``).
  """
  implementation = resolve_resize_implementation(implementation)
  x = _resize_axis(images, images.ndim - 3, height, implementation)
  return _resize_axis(x, images.ndim - 2, width, implementation)


class EfficientNetEncoder(nn.Module):
  """Float images in [0, 1] [B, H, W, 3] + context [B, D] -> features.

  The images are resized to ``resolution`` (the variant's, 300 for B3, unless overridden),
  scaled to [0, 255] and run through the FiLM-EfficientNet; then ``conv1x1`` (no bias) maps the
  top features to ``output_channels`` and a final FiLM conditions them. With ``pooling`` the
  result is averaged over space ([B, C]), else [B, h, w, C].

  Attributes:
    model_variant: "b0" ... "b7".
    resolution: input size of the EfficientNet (None: the variant's).
    early_film: FiLM after every EfficientNet block.
    pooling: global average pooling of the output.
    output_channels: channels of ``conv1x1`` (512 in RT-1).
    padding: the EfficientNet's stride-2 padding, "keras" (RT-1) or "same" (RT-1-X).
    batch_norm_momentum: the EfficientNet's BatchNorm decay (Keras' 0.99 by default).
    depthwise_implementation: the EfficientNet's depthwise formulation (compute only).
    fold_batch_norm: the EfficientNet's BatchNorms folded into its convolutions (inference
      only; ``batch_norm_folding``).
    remat_blocks: the EfficientNet's MBConv blocks recomputed in the backward pass (training
      memory; compute only).
    weights: optional path of a converted ImageNet checkpoint (see
      ``convert_keras``); used by ``init`` when this module is the top-level module, and by
      ``load_pretrained_efficientnet`` for a network that contains it.
    dtype: computation dtype.
  """

  model_variant: str = "b3"
  resolution: int | None = None
  early_film: bool = True
  pooling: bool = True
  output_channels: int = 512
  drop_connect_rate: float = 0.2
  padding: str = "keras"
  batch_norm_momentum: float = BN_MOMENTUM
  depthwise_implementation: str = "auto"
  fold_batch_norm: bool = False
  remat_blocks: bool = False
  weights: str | None = None
  dtype: Any = None

  @property
  def input_resolution(self) -> int:
    return self.resolution or VARIANTS[self.model_variant].resolution

  @nn.compact
  def __call__(self, images: jax.Array, context: jax.Array | None = None,
               train: bool = False) -> jax.Array:
    if images.dtype == jnp.uint8:
      raise ValueError("EfficientNetEncoder expects float images in [0, 1], got uint8 (use "
                       "preprocessors.convert_dtype_and_crop_images first)")
    if self.model_variant not in VARIANTS:
      raise ValueError(f"unknown EfficientNet variant {self.model_variant!r}; choose from "
                       f"{sorted(VARIANTS)}")
    v = VARIANTS[self.model_variant]
    size = self.input_resolution
    x = resize_bilinear(images.astype(jnp.float32), size, size) * 255.0
    net = EfficientNet(v.width_coefficient, v.depth_coefficient, include_film=self.early_film,
                       drop_connect_rate=self.drop_connect_rate, padding=self.padding,
                       batch_norm_momentum=self.batch_norm_momentum,
                       depthwise_implementation=self.depthwise_implementation,
                       fold_batch_norm=self.fold_batch_norm, remat_blocks=self.remat_blocks,
                       dtype=self.dtype, name="net")
    features = net(x, context if self.early_film else None, train=train)
    if context is not None:
      features = nn.Conv(self.output_channels, (1, 1), padding="SAME", use_bias=False,
                         kernel_init=nn.initializers.variance_scaling(
                             1.0, "fan_in", "truncated_normal"),
                         dtype=self.dtype, name="conv1x1")(features)
      features = FilmConditioning(self.output_channels, dtype=self.dtype,
                                  name="film_layer")(features, context)
    if not self.pooling:
      return features
    return jnp.mean(features, axis=(1, 2))

  def init(self, rngs, *args, **kwargs):  # pylint: disable=arguments-differ
    """Module.init, then the converted ImageNet weights of ``self.weights`` when given."""
    variables = super().init(rngs, *args, **kwargs)
    if self.weights is None:
      return variables
    return load_pretrained_efficientnet(variables, self.weights, path=("net",))


def load_pretrained_efficientnet(variables: Any, weights_dir: str,
                                 path: tuple[str, ...]) -> dict:
  """Replaces the EfficientNet sub-tree at ``path`` of ``variables`` by a converted checkpoint.

  ``weights_dir`` is an output of ``python -m robotics_transformer.film_efficientnet.
  convert_keras``: an Orbax checkpoint of ``{"params": ..., "batch_stats": ...}`` for an
  ``EfficientNet``. Its FiLM layers (absent from ImageNet models) stay as initialised (the
  identity). Every converted leaf must exist in ``variables`` with the same shape.
  """
  from robotics_transformer.film_efficientnet import convert_keras  # pylint: disable=g-import-not-at-top
  pretrained = convert_keras.load_converted(weights_dir)
  variables = flax.core.unfreeze(variables)
  for collection, tree in pretrained.items():
    if collection not in variables:
      raise ValueError(f"{weights_dir}: collection {collection!r} absent from the model")
    target = variables[collection]
    for key in path:
      if key not in target:
        raise ValueError(f"{weights_dir}: model has no sub-tree {'/'.join(path)} in "
                         f"{collection!r}")
      target = target[key]
    _overwrite(target, tree, f"{collection}/{'/'.join(path)}", weights_dir)
  return variables


def _overwrite(target: dict, source: dict, where: str, origin: str) -> None:
  for key, value in source.items():
    if key not in target:
      raise ValueError(f"{origin}: {where}/{key} is not a variable of the model")
    if isinstance(value, dict):
      _overwrite(target[key], value, f"{where}/{key}", origin)
      continue
    if tuple(target[key].shape) != tuple(value.shape):
      raise ValueError(f"{origin}: {where}/{key} has shape {tuple(value.shape)}, the model "
                       f"expects {tuple(target[key].shape)}")
    target[key] = jnp.asarray(value, target[key].dtype)
