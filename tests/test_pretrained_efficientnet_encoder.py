"""The encoder's bilinear resize, in both formulations, against TF2's
``tf.image.resize(method="bilinear")`` (the original's), against a per-pixel loop of TF's kernel
formula, and against ``jax.image.resize``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotics_transformer.film_efficientnet.pretrained_efficientnet_encoder import (
    resize_bilinear, resolve_resize_implementation)

SIZES = [((256, 320), (300, 300)),   # the lent simulator's frames -> the B3's input
         ((128, 160), (128, 128)), ((64, 80), (300, 300)), ((7, 5), (3, 11)), ((1, 4), (5, 2)),
         ((300, 300), (37, 300))]


def _tf_kernel_loop(x, height, width):
  """TF's bilinear kernel (half-pixel centres, float32 coordinates), one output pixel at a
  time: in = (out + 0.5) * in_size / out_size - 0.5, lower = max(floor(in), 0),
  upper = min(ceil(in), in_size - 1), lerp = in - floor(in)."""
  f32 = np.float32

  def taps(size_in, size_out, i):
    source = (f32(i) + f32(0.5)) * (f32(size_in) / f32(size_out)) - f32(0.5)
    lerp = source - np.floor(source)
    return (int(max(np.floor(source), 0)), int(min(np.ceil(source), size_in - 1)), lerp)

  out = np.zeros(x.shape[:-3] + (height, width, x.shape[-1]), f32)
  for i in range(height):
    top, bottom, dy = taps(x.shape[-3], height, i)
    for j in range(width):
      left, right, dx = taps(x.shape[-2], width, j)
      upper = x[..., top, left, :] + (x[..., top, right, :] - x[..., top, left, :]) * dx
      lower = x[..., bottom, left, :] + (x[..., bottom, right, :] - x[..., bottom, left, :]) * dx
      out[..., i, j, :] = upper + (lower - upper) * dy
  return out


IMPLEMENTATIONS = ["gather", "matmul"]


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
@pytest.mark.parametrize("size_in, size_out", SIZES)
def test_resize_equals_tfs_kernel_formula_and_jax_image(size_in, size_out, implementation):
  x = np.random.default_rng(0).uniform(0, 1, (2, *size_in, 3)).astype(np.float32)
  got = np.asarray(jax.jit(lambda v: resize_bilinear(v, *size_out, implementation))(
      jnp.asarray(x)))
  assert got.shape == (2, *size_out, 3) and got.dtype == np.float32
  np.testing.assert_allclose(got, _tf_kernel_loop(x, *size_out), atol=5e-7)
  reference = jax.image.resize(x, (2, *size_out, 3), method="linear", antialias=False)
  np.testing.assert_allclose(got, np.asarray(reference), atol=1e-5)


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
@pytest.mark.parametrize("size_in, size_out", SIZES[:3])
def test_resize_equals_tensorflow(size_in, size_out, implementation):
  tf = pytest.importorskip("tensorflow", reason="the reference needs the 'tf' extra")
  x = np.random.default_rng(1).uniform(0, 1, (3, *size_in, 3)).astype(np.float32)
  got = resize_bilinear(jnp.asarray(x), *size_out, implementation)
  np.testing.assert_allclose(np.asarray(got),
                             tf.image.resize(x, size_out, method="bilinear").numpy(), atol=5e-7)


@pytest.mark.parametrize("implementation", IMPLEMENTATIONS)
def test_resize_keeps_leading_axes_and_returns_same_size_images_unchanged(implementation):
  x = jnp.arange(2 * 3 * 4 * 5 * 3, dtype=jnp.float32).reshape(2, 3, 4, 5, 3)
  assert resize_bilinear(x, 4, 5, implementation) is x
  y = resize_bilinear(x, 8, 10, implementation)
  assert y.shape == (2, 3, 8, 10, 3)
  # A linear ramp along an axis stays linear inside the edges (half-pixel centres).
  ramp = jnp.broadcast_to(jnp.arange(5, dtype=jnp.float32)[None, :, None], (4, 5, 1))
  np.testing.assert_allclose(np.asarray(resize_bilinear(ramp, 4, 10, implementation))[0, 1:-1, 0],
                             (np.arange(1, 9) + 0.5) / 2 - 0.5, atol=1e-6)


def test_auto_takes_gathers_on_the_cpu_and_matmuls_elsewhere(monkeypatch):
  assert resolve_resize_implementation("gather") == "gather"
  monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
  assert resolve_resize_implementation("auto") == "gather"
  monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
  assert resolve_resize_implementation("auto") == "matmul"


def test_unknown_implementation_is_refused_before_any_compute():
  with pytest.raises(ValueError, match=r"expected one of \('auto', 'gather', 'matmul'\), got 'dense'"):
    resize_bilinear(jnp.zeros((1, 4, 4, 3)), 2, 2, "dense")
