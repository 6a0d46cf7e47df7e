"""Transformer against a float64 numpy implementation of the original block (pre-LN Keras
MultiHeadAttention, one linear feed-forward, residuals, no final LayerNorm)."""

import jax
from jax import ad_checkpoint
import jax.numpy as jnp
import numpy as np

from robotics_transformer.transformer import Transformer


def layer_norm(x, p):
  mu = x.mean(-1, keepdims=True)
  var = ((x - mu) ** 2).mean(-1, keepdims=True)
  return (x - mu) / np.sqrt(var + 1e-6) * p["scale"] + p["bias"]


def mha(x, p, mask, key_dim):
  q = np.einsum("bsw,whd->bshd", x, p["query"]["kernel"]) + p["query"]["bias"]
  k = np.einsum("bsw,whd->bshd", x, p["key"]["kernel"]) + p["key"]["bias"]
  v = np.einsum("bsw,whd->bshd", x, p["value"]["kernel"]) + p["value"]["bias"]
  scores = np.einsum("bqhd,bkhd->bhqk", q / np.sqrt(key_dim), k)
  scores = scores + (1.0 - mask) * -1e9  # Keras' masked softmax.
  w = np.exp(scores - scores.max(-1, keepdims=True))
  w /= w.sum(-1, keepdims=True)
  out = np.einsum("bhqk,bkhd->bqhd", w, v)
  return np.einsum("bqhd,hdw->bqw", out, p["out"]["kernel"]) + p["out"]["bias"], w


def reference(p, x, mask, num_layers, key_dim):
  seq = x.shape[1]
  x = x @ p["token_emb"]["kernel"] + p["token_emb"]["bias"]
  x = x + (np.eye(seq) @ p["position_emb"]["kernel"] + p["position_emb"]["bias"])[None]
  scores = []
  for i in range(num_layers):
    lp = p[f"layer_{i}"]
    y, w = mha(layer_norm(x, lp["layernorm1"]), lp["mha1"], mask, key_dim)
    scores.append(w)
    x = x + y
    x = x + layer_norm(x, lp["layernorm2"]) @ lp["ff"]["kernel"] + lp["ff"]["bias"]
  return x @ p["output_tokens"]["kernel"] + p["output_tokens"]["bias"], scores


def test_matches_float64_reference():
  rng = np.random.default_rng(0)
  b, s, d = 2, 10, 12
  model = Transformer(num_layers=2, layer_size=4, num_heads=3, feed_forward_size=16,
                      dropout_rate=0.1, vocab_size=7, return_attention_scores=True)
  x = rng.normal(size=(b, s, d))
  mask = np.tril(np.ones((s, s)))
  mask[5, 2] = 0
  variables = model.init(jax.random.PRNGKey(0), jnp.asarray(x, jnp.float32), jnp.asarray(mask))
  params = jax.tree_util.tree_map(lambda a: rng.normal(size=a.shape) * 0.3, variables["params"])
  logits, scores = jax.jit(model.apply)(
      {"params": jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), params)},
      jnp.asarray(x, jnp.float32), jnp.asarray(mask))
  ref_logits, ref_scores = reference(params, x, mask, 2, 4)
  assert logits.shape == (b, s, 7) and logits.dtype == jnp.float32
  np.testing.assert_allclose(np.asarray(logits), ref_logits, rtol=1e-3, atol=1e-3)
  for ours, ref in zip(scores, ref_scores):
    np.testing.assert_allclose(np.asarray(ours), ref, rtol=1e-4, atol=1e-5)
    assert np.all(np.asarray(ours)[:, :, 5, 2] < 1e-6)  # masked key gets no weight


def test_dropout_only_in_training():
  model = Transformer(num_layers=1, layer_size=4, num_heads=2, feed_forward_size=8,
                      dropout_rate=0.5, vocab_size=5)
  x = jnp.asarray(np.random.default_rng(1).normal(size=(1, 6, 8)), jnp.float32)
  mask = jnp.tril(jnp.ones((6, 6)))
  variables = model.init(jax.random.PRNGKey(0), x, mask)
  a = model.apply(variables, x, mask)
  b = model.apply(variables, x, mask, train=True, rngs={"dropout": jax.random.PRNGKey(3)})
  np.testing.assert_array_equal(np.asarray(a), np.asarray(model.apply(variables, x, mask)))
  assert not np.allclose(np.asarray(a), np.asarray(b))


def _loss_and_grads(model, x, mask, variables):
  loss = lambda v: jnp.mean(model.apply(v, x, mask, train=True,
                                        rngs={"dropout": jax.random.PRNGKey(7)}) ** 2)
  return jax.jit(jax.value_and_grad(loss))(variables)


def test_remat_layers_keeps_parameters_values_and_gradients():
  x = jnp.asarray(np.random.default_rng(2).normal(size=(2, 9, 6)), jnp.float32)
  mask = jnp.tril(jnp.ones((9, 9)))
  plain = Transformer(num_layers=3, layer_size=4, num_heads=2, feed_forward_size=8,
                      dropout_rate=0.3, vocab_size=5)
  variables = plain.init(jax.random.PRNGKey(0), x, mask)
  remat = plain.clone(remat_layers=True)
  remat_variables = remat.init(jax.random.PRNGKey(0), x, mask)
  assert (jax.tree_util.tree_map(jnp.shape, remat_variables)
          == jax.tree_util.tree_map(jnp.shape, variables))  # same names: checkpoints load
  loss, grads = _loss_and_grads(plain, x, mask, variables)
  remat_loss, remat_grads = _loss_and_grads(remat, x, mask, variables)
  # Same dropout masks in the recomputation, so training is the same function.
  np.testing.assert_allclose(float(remat_loss), float(loss), rtol=1e-6)
  jax.tree_util.tree_map(
      lambda a, b: np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5,
                                              atol=1e-7), remat_grads, grads)


def test_remat_layers_saves_no_attention_tensors_for_the_backward_pass(capsys):
  """What autodiff keeps from the forward pass (``jax.ad_checkpoint.print_saved_residuals``):
  without recomputation every block's [B, heads, S, S] attention tensors, with it none (the
  blocks' inputs are kept and the rest recomputed)."""
  s = 12
  x = jnp.zeros((2, s, 16), jnp.float32)
  mask = jnp.tril(jnp.ones((s, s)))
  attention_shape = "[2,4,12,12]"

  def saved_attention_tensors(remat_layers):
    model = Transformer(num_layers=3, layer_size=8, num_heads=4, feed_forward_size=16,
                        dropout_rate=0.1, vocab_size=5, remat_layers=remat_layers)
    variables = model.init(jax.random.PRNGKey(0), x, mask)
    loss = lambda v: jnp.sum(model.apply(v, x, mask, train=True,
                                         rngs={"dropout": jax.random.PRNGKey(1)}))
    capsys.readouterr()
    ad_checkpoint.print_saved_residuals(loss, variables)
    lines = capsys.readouterr().out.splitlines()
    assert lines, "print_saved_residuals printed nothing"
    return sum(attention_shape in line for line in lines)

  assert saved_attention_tensors(False) >= 3  # at least one per block
  assert saved_attention_tensors(True) == 0
