"""Depthwise 2-D convolution (Keras ``DepthwiseConv2D``, depth multiplier 1) with two
formulations of the same arithmetic.

``"grouped"`` is ``lax.conv_general_dilated`` with ``feature_group_count = C`` (what
``nn.Conv(..., feature_group_count=C)`` runs). ``"shifted"`` writes the convolution out as a
sum of ``k * k`` strided slices of the padded input times one kernel row each::

    y[b, i, j, c] = sum_{di, dj} x_pad[b, i * s + di, j * s + dj, c] * w[di, dj, 0, c]

which XLA fuses into elementwise loops. On XLA:CPU the grouped convolution's forward and
backward passes are 5-12x slower than the shifted sums at the tiny EfficientNet's shapes; on an
H100 the bfloat16 ``rt1`` train step at batch 64 takes 188.4 ms grouped (cuDNN's depthwise
kernels) and 266.0 ms shifted (``benchmarks/train_throughput.py --depthwise``;
``benchmarks/results/train_profile_h100.md``). So ``"auto"`` (the default) takes ``"shifted"``
on the CPU backend and ``"grouped"`` elsewhere. Both give the same result up
to float summation order. Parameters are identical (``kernel`` [k, k, 1, C], as ``nn.Conv``),
so checkpoints do not depend on the choice.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from robotics_transformer.film_efficientnet import backend_choice

IMPLEMENTATIONS = ("auto", "grouped", "shifted")
PADDINGS = ("SAME", "VALID")


def _same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
  """TF/XLA ``SAME``: output ceil(size / stride), the odd pad row/col after."""
  out = -(-size // stride)
  total = max((out - 1) * stride + kernel - size, 0)
  return total // 2, total - total // 2


def depthwise_shifted(x: jax.Array, kernel: jax.Array, stride: int, padding: str) -> jax.Array:
  """Depthwise convolution as a sum of strided slices.

  Args:
    x: [B, H, W, C].
    kernel: [k, k, 1, C].
    stride: the same in both spatial dimensions.
    padding: "SAME" or "VALID".

  Returns:
    [B, H', W', C] with H' = ceil(H / stride) ("SAME") or (H - k) // stride + 1 ("VALID").
  """
  k = kernel.shape[0]
  if padding == "SAME":
    x = jnp.pad(x, ((0, 0), _same_padding(x.shape[1], k, stride),
                    _same_padding(x.shape[2], k, stride), (0, 0)))
  out_h = (x.shape[1] - k) // stride + 1
  out_w = (x.shape[2] - k) // stride + 1
  total = None
  for di in range(k):
    for dj in range(k):
      window = jax.lax.slice(x, (0, di, dj, 0),
                             (x.shape[0], di + (out_h - 1) * stride + 1,
                              dj + (out_w - 1) * stride + 1, x.shape[3]),
                             (1, stride, stride, 1))
      term = window * kernel[di, dj, 0]
      total = term if total is None else total + term
  return total


def depthwise_grouped(x: jax.Array, kernel: jax.Array, stride: int, padding: str) -> jax.Array:
  """The same convolution through ``lax.conv_general_dilated`` (one group per channel)."""
  return jax.lax.conv_general_dilated(
      x, kernel, (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"),
      feature_group_count=x.shape[-1])


def resolve_implementation(impl: str) -> str:
  """``impl`` with "auto" replaced by this backend's choice (module docstring)."""
  return backend_choice.resolve("depthwise implementation", impl, IMPLEMENTATIONS,
                                on_cpu="shifted", elsewhere="grouped")


class DepthwiseConv(nn.Module):
  """Depthwise convolution, parameter ``kernel`` [k, k, 1, C] (and ``bias`` [C] with
  ``use_bias``).

  Attributes:
    kernel_size: k.
    strides: the spatial stride.
    padding: "SAME" or "VALID".
    kernel_init: initialiser of the [k, k, 1, C] kernel.
    implementation: "auto", "grouped" or "shifted" (module docstring).
    use_bias: add a learned per-channel bias (zeros at init); Keras' layer in EfficientNet has
      none, a BatchNorm folded into the kernel needs one.
    dtype: computation dtype (None: the input's); the kernel is stored float32.
  """

  kernel_size: int
  strides: int = 1
  padding: str = "SAME"
  kernel_init: Callable[..., Any] = nn.initializers.lecun_normal()
  implementation: str = "auto"
  use_bias: bool = False
  dtype: Any = None

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    if self.padding not in PADDINGS:
      raise ValueError(f"DepthwiseConv: padding must be one of {PADDINGS}, got "
                       f"{self.padding!r}")
    k = self.kernel_size
    kernel = self.param("kernel", self.kernel_init, (k, k, 1, x.shape[-1]), jnp.float32)
    dtype = self.dtype or jnp.result_type(x.dtype, kernel.dtype)
    x, kernel = x.astype(dtype), kernel.astype(dtype)
    if resolve_implementation(self.implementation) == "shifted":
      y = depthwise_shifted(x, kernel, self.strides, self.padding)
    else:
      y = depthwise_grouped(x, kernel, self.strides, self.padding)
    if self.use_bias:
      y = y + self.param("bias", nn.initializers.zeros, (x.shape[-1],), jnp.float32).astype(dtype)
    return y
