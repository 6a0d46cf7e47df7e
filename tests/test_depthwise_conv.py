"""DepthwiseConv against a float64 numpy loop (the convolution's definition) and its two
formulations against each other, values and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotics_transformer.film_efficientnet import depthwise_conv as dw


def _reference(x, w, stride, padding):
  """y[b, i, j, c] = sum_{di, dj} x_pad[b, i*s + di, j*s + dj, c] * w[di, dj, 0, c]."""
  x = np.asarray(x, np.float64)
  w = np.asarray(w, np.float64)
  k = w.shape[0]
  if padding == "SAME":
    pads = []
    for size in x.shape[1:3]:
      out = -(-size // stride)
      total = max((out - 1) * stride + k - size, 0)
      pads.append((total // 2, total - total // 2))
    x = np.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
  out_h, out_w = (x.shape[1] - k) // stride + 1, (x.shape[2] - k) // stride + 1
  y = np.zeros((x.shape[0], out_h, out_w, x.shape[3]))
  for i in range(out_h):
    for j in range(out_w):
      patch = x[:, i * stride:i * stride + k, j * stride:j * stride + k]   # [B, k, k, C]
      y[:, i, j] = np.einsum("bxyc,xyc->bc", patch, w[:, :, 0])
  return y


CASES = [(7, 3, 1, "SAME"), (8, 3, 2, "SAME"), (9, 5, 2, "SAME"), (10, 5, 1, "VALID"),
         (9, 3, 2, "VALID")]


@pytest.mark.parametrize("size, k, stride, padding", CASES)
@pytest.mark.parametrize("impl", ["grouped", "shifted"])
def test_matches_the_definition(size, k, stride, padding, impl):
  rng = np.random.default_rng(size + k)
  x = rng.normal(size=(2, size, size + 1, 3)).astype(np.float32)
  w = rng.normal(size=(k, k, 1, 3)).astype(np.float32)
  fn = dw.depthwise_shifted if impl == "shifted" else dw.depthwise_grouped
  np.testing.assert_allclose(np.asarray(fn(jnp.asarray(x), jnp.asarray(w), stride, padding)),
                             _reference(x, w, stride, padding), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("size, k, stride, padding", CASES[:3])
def test_gradients_agree(size, k, stride, padding):
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.normal(size=(2, size, size, 4)), jnp.float32)
  w = jnp.asarray(rng.normal(size=(k, k, 1, 4)), jnp.float32)
  cot = None
  grads = {}
  for name, fn in (("grouped", dw.depthwise_grouped), ("shifted", dw.depthwise_shifted)):
    y = fn(x, w, stride, padding)
    cot = jnp.asarray(rng.normal(size=y.shape), jnp.float32) if cot is None else cot
    grads[name] = jax.grad(lambda a, b: jnp.sum(fn(a, b, stride, padding) * cot),
                           argnums=(0, 1))(x, w)
  for g, s in zip(grads["grouped"], grads["shifted"]):
    np.testing.assert_allclose(np.asarray(s), np.asarray(g), rtol=1e-4, atol=1e-4)


def test_module_parameters_are_those_of_a_grouped_nn_conv():
  import flax.linen as nn
  x = jnp.ones((1, 6, 6, 5))
  ours = dw.DepthwiseConv(3, 2).init(jax.random.PRNGKey(0), x)
  flax_conv = nn.Conv(5, (3, 3), strides=(2, 2), feature_group_count=5, use_bias=False,
                      kernel_init=nn.initializers.lecun_normal()).init(jax.random.PRNGKey(0), x)
  assert jax.tree_util.tree_structure(ours) == jax.tree_util.tree_structure(flax_conv)
  np.testing.assert_array_equal(ours["params"]["kernel"], flax_conv["params"]["kernel"])
  for impl in dw.IMPLEMENTATIONS:
    y = dw.DepthwiseConv(3, 2, implementation=impl).apply(ours, x)
    np.testing.assert_allclose(y, nn.Conv(5, (3, 3), strides=(2, 2), feature_group_count=5,
                                          use_bias=False).apply(flax_conv, x), rtol=1e-5)


def test_auto_and_bad_names():
  assert dw.resolve_implementation("auto") == (
      "shifted" if jax.default_backend() == "cpu" else "grouped")
  with pytest.raises(ValueError, match="implementation"):
    dw.resolve_implementation("fft")
  with pytest.raises(ValueError, match="padding"):
    dw.DepthwiseConv(3, padding="same").init(jax.random.PRNGKey(0), jnp.ones((1, 4, 4, 2)))
