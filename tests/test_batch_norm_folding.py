"""film_efficientnet.batch_norm_folding: inference BatchNorms folded into the convolutions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotics_transformer import configs, models
from robotics_transformer.configs import ablations
from robotics_transformer.film_efficientnet import batch_norm_folding as bnf
from robotics_transformer.film_efficientnet import film_efficientnet_encoder as effnet
from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy, random_observation


def random_statistics(variables, seed=0):
  """``variables`` with BatchNorm statistics and affine parameters far from their init (zero
  mean, unit variance, identity affine), so a folding that drops a term shows."""
  rng = np.random.default_rng(seed)

  def edit(path, x):
    name = jax.tree_util.keystr(path)
    if "normalization" in name:
      return x
    if name.endswith("['var']"):
      return x * rng.uniform(0.2, 3.0, x.shape).astype(np.float32)
    if name.endswith("['mean']") or (name.endswith("['bias']") and "bn" in name):
      return x + rng.normal(0, 0.5, x.shape).astype(np.float32)
    if name.endswith("['scale']") and "bn" in name:
      return x * rng.uniform(0.5, 1.5, x.shape).astype(np.float32)
    return x

  return jax.tree_util.tree_map_with_path(edit, variables)


def test_fold_conv_batch_norm_matches_the_float64_formula():
  rng = np.random.default_rng(1)
  x = rng.normal(size=(5, 7))
  kernel = rng.normal(size=(1, 1, 7, 4)).astype(np.float32)
  scale, bias = rng.uniform(0.5, 2, 4), rng.normal(size=4)
  mean, var = rng.normal(size=4), rng.uniform(0.1, 3, 4)
  eps = 1e-3
  # Reference: the 1 x 1 convolution, then Keras' inference BatchNorm, in float64.
  y = x @ kernel[0, 0].astype(np.float64)
  want = (y - mean) / np.sqrt(var + eps) * scale + bias
  folded_kernel, folded_bias = bnf.fold_conv_batch_norm(kernel, scale, bias, mean, var, eps)
  assert folded_kernel.dtype == np.float32 and folded_bias.shape == (4,)
  np.testing.assert_allclose(x @ folded_kernel[0, 0].astype(np.float64) + folded_bias, want,
                             rtol=1e-6, atol=1e-6)


def test_depthwise_kernel_scales_its_channel_axis():
  rng = np.random.default_rng(2)
  kernel = rng.normal(size=(3, 3, 1, 6))
  scale, var = rng.uniform(0.5, 2, 6), rng.uniform(0.1, 3, 6)
  folded, bias = bnf.fold_conv_batch_norm(kernel, scale, np.zeros(6), np.ones(6), var, 0.0)
  s = scale / np.sqrt(var)
  np.testing.assert_allclose(folded, kernel * s[None, None, None, :], rtol=1e-6)
  np.testing.assert_allclose(bias, -s, rtol=1e-6)
  with pytest.raises(ValueError, match="expected 6 channels"):
    bnf.fold_conv_batch_norm(kernel, scale[:5], np.zeros(5), np.ones(5), var[:5])


def test_folded_efficientnet_matches_the_unfolded_one(tiny_efficientnet):
  net, variables = tiny_efficientnet
  variables = random_statistics(variables)
  folded, count = bnf.fold_batch_norm(variables)
  # Every BatchNorm of the tiny net: stem, top, and per block the expansion (blocks with
  # expand_ratio 6), depthwise and projection BatchNorms.
  blocks = effnet.block_layout(0.25, 0.5)
  assert count == 2 + sum(2 + (b.expand_ratio != 1) for b in blocks)
  assert set(folded["batch_stats"]) == {"normalization_mean", "normalization_variance"}
  assert "stem_bn" not in folded["params"] and "bias" in folded["params"]["stem_conv"]
  assert "bn" not in folded["params"]["block1a"] and "bias" in folded["params"]["block1a"]["dwconv"]
  rng = np.random.default_rng(0)
  x = jnp.asarray(rng.uniform(0, 255, (3, 48, 40, 3)), jnp.float32)
  ctx = jnp.asarray(rng.normal(size=(3, 512)), jnp.float32)
  want = np.asarray(jax.jit(net.apply)(variables, x, ctx))
  folded_net = net.clone(fold_batch_norm=True)
  got = np.asarray(jax.jit(folded_net.apply)(folded, x, ctx))
  assert np.abs(want).max() > 0.1
  np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())
  # The folded module's own variables have the folded tree's structure and shapes.
  shapes = jax.eval_shape(lambda: folded_net.init(jax.random.PRNGKey(0), x, ctx))
  assert (jax.tree_util.tree_structure(jax.tree_util.tree_map(np.shape, dict(shapes)))
          == jax.tree_util.tree_structure(jax.tree_util.tree_map(np.shape, folded)))
  with pytest.raises(ValueError, match="is for inference"):
    folded_net.apply(folded, x, ctx, train=True)


def test_fold_errors_name_the_variable(tiny_efficientnet):
  _, variables = tiny_efficientnet
  folded, _ = bnf.fold_batch_norm(variables)
  with pytest.raises(ValueError, match="params/stem_conv already has a bias"):
    # Folded again, with the BatchNorms put back: the convs already have biases.
    bnf.fold_batch_norm({"params": {**folded["params"], "stem_bn": variables["params"]["stem_bn"]},
                         "batch_stats": variables["batch_stats"]})
  stats = dict(variables["batch_stats"])
  del stats["top_bn"]
  with pytest.raises(ValueError, match="batch_stats/top_bn: missing"):
    bnf.fold_batch_norm({"params": variables["params"], "batch_stats": stats})
  with pytest.raises(ValueError, match="no 'params'"):
    bnf.fold_batch_norm({"batch_stats": stats})


def test_folded_policy_gives_the_same_logits(tiny_variables):
  config = configs.get_config("tiny")
  variables = random_statistics(tiny_variables, seed=3)
  plain = SequencePolicy(config, variables)
  folded = SequencePolicy(config, variables, fold_batch_norm=True)
  assert folded.network.fold_batch_norm and not plain.network.fold_batch_norm
  s0, s1 = plain.initial_state(2), folded.initial_state(2)
  for i in range(config.model.time_sequence_length + 1):  # past a full window of frames
    obs = random_observation(plain, 2, seed=i)
    _, s0, info0 = plain.step_with_info(s0, obs)
    _, s1, info1 = folded.step_with_info(s1, obs)
    want = np.asarray(info0["action_logits"])
    np.testing.assert_allclose(np.asarray(info1["action_logits"]), want, rtol=1e-4,
                               atol=1e-4 * np.abs(want).max())


@pytest.mark.parametrize("row, message", [("bcz", "'bcz' network has no foldable"),
                                          ("gato", "'gato' network's variables hold no")])
def test_networks_without_an_efficientnet_are_refused(row, message):
  config = ablations.get_config(row, "tiny")
  network = models.build_network(config.model)
  # Shapes suffice: the refusal comes before any value is read (no initialisation to wait for).
  variables = jax.eval_shape(lambda key: models.init_variables(network, config.model, key),
                             jax.random.PRNGKey(0))
  with pytest.raises(ValueError, match=message):
    SequencePolicy(config, variables, fold_batch_norm=True)
