"""TransformerNetwork against the original's behaviour (rt1_architecture.md): mask, token
positions, loss normalisation, inference with cache, one pass vs the original's 11 passes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotics_transformer import models
from robotics_transformer.transformer_network import (action_logit_positions, advance_window,
                                                      make_attention_mask, next_state)


def original_mask(t, n, a):
  """Independent construction following the original's double loop."""
  step = n + a
  length = t * step

  def action_index(k):
    return -1 if k % step < n else k // step

  mask = np.tril(np.ones((length, length), np.int32))
  for i in range(length):
    for j in range(length):
      ai, aj = action_index(i), action_index(j)
      if ai != -1 and aj != -1 and (aj < ai or (aj == ai and j <= i)):
        mask[i, j] -= 1
  return mask


@pytest.mark.parametrize("t,n,a", [(6, 8, 11), (6, 81, 11), (2, 3, 4), (1, 8, 11)])
def test_attention_mask(t, n, a):
  np.testing.assert_array_equal(make_attention_mask(t, n, a), original_mask(t, n, a))


def test_mask_semantics_released():
  mask = make_attention_mask(6, 8, 11)
  assert mask.shape == (114, 114)
  # An action position attends only to image positions, causally.
  i = 2 * 19 + 8 + 3  # step 2, action dim 3
  attended = np.nonzero(mask[i])[0]
  assert all(j % 19 < 8 for j in attended) and attended.max() == 2 * 19 + 7
  # An image position attends causally to everything before it.
  np.testing.assert_array_equal(mask[19 + 4, :19 + 5], 1)


def test_logit_positions():
  pos = action_logit_positions(6, 8, 11)
  assert pos[0, 0] == 7 and pos[0, 10] == 17 and pos[5, 0] == 5 * 19 + 7
  assert pos.shape == (6, 11)


def _episode(config, length, seed=0):
  rng = np.random.default_rng(seed)
  images = rng.integers(0, 256, (2, length, config.image_height, config.image_width, 3),
                        dtype=np.uint8)
  context = rng.normal(size=(2, length, 512)).astype(np.float32)
  return jnp.asarray(images), jnp.asarray(context)


@pytest.fixture(scope="module")
def random_variables(tiny_variables):
  """Tiny variables with FiLM layers perturbed (so the context matters) and random BN stats."""
  rng = np.random.default_rng(5)

  def perturb(path, leaf):
    name = jax.tree_util.keystr(path)
    if "film" in name or "projection" in name:
      return jnp.asarray(rng.normal(size=leaf.shape) * 0.02, leaf.dtype)
    return leaf
  params = jax.tree_util.tree_map_with_path(perturb, tiny_variables["params"])
  return {"params": params, "batch_stats": tiny_variables["batch_stats"]}


def test_training_call_shapes_and_loss(tiny_network, random_variables, tiny_config):
  images, context = _episode(tiny_config.model, 6)
  actions = models.dummy_actions(tiny_network, 2, 6)
  rng = np.random.default_rng(1)
  actions["world_vector"] = jnp.asarray(rng.uniform(-1, 1, (2, 6, 3)), jnp.float32)
  obs = {"image": images, "natural_language_embedding": context}
  out = jax.jit(tiny_network.apply)(random_variables, obs, actions)
  logits = np.asarray(out["action_logits"], np.float64)
  assert logits.shape == (2, 6, 11, 256)
  labels = np.asarray(out["action_labels"])
  np.testing.assert_array_equal(labels, np.asarray(tiny_network.action_tokenizer.tokenize(actions)))
  # Cross-entropy / (B * T * 19), averaged over the 11 targets.
  log_probs = logits - np.log(np.exp(logits - logits.max(-1, keepdims=True)).sum(-1, keepdims=True)) \
      - logits.max(-1, keepdims=True)
  ce = -np.take_along_axis(log_probs, labels[..., None], -1)[..., 0]
  np.testing.assert_allclose(np.asarray(out["action_loss"]), (ce / (2 * 6 * 19)).mean(-1),
                             rtol=1e-4)
  assert set(out["actions"]) == set(tiny_network.action_tokenizer.action_spec)


def _eval_window_logits(network, variables, images, context):
  obs = {"image": images, "natural_language_embedding": context}
  actions = models.dummy_actions(network, images.shape[0], images.shape[1])
  return np.asarray(jax.jit(network.apply)(variables, obs, actions)["action_logits"])


def test_cached_inference_equals_fresh_window(tiny_network, random_variables, tiny_config):
  """Stepping frame by frame (past T, so the cache rolls) gives the logits of a fresh
  training-mode pass (dropout off) over the same window."""
  t_len = tiny_network.time_sequence_length
  length = t_len + 2
  images, context = _episode(tiny_config.model, length, seed=2)
  step = jax.jit(functools.partial(tiny_network.apply, method=tiny_network.infer_step))
  state = tiny_network.initial_state(2)
  for i in range(length):
    obs = {"image": images[:, i], "natural_language_embedding": context[:, i]}
    _, state, aux = step(random_variables, obs, state)
    start = max(0, i - t_len + 1)
    window_images = images[:, start:start + t_len]
    window_context = context[:, start:start + t_len]
    if window_images.shape[1] < t_len:  # early steps: pad the future slots with any frames
      pad = t_len - window_images.shape[1]
      window_images = jnp.concatenate([window_images, images[:, -pad:]], axis=1)
      window_context = jnp.concatenate([window_context, context[:, -pad:]], axis=1)
    fresh = _eval_window_logits(tiny_network, random_variables, window_images, window_context)
    slot = min(i, t_len - 1)
    np.testing.assert_allclose(np.asarray(aux["action_logits"]), fresh[:, slot],
                               rtol=2e-4, atol=2e-4)
    np.testing.assert_array_equal(np.asarray(aux["action_tokens"]),
                                  fresh[:, slot].argmax(-1))
    assert np.all(np.asarray(state["seq_idx"]) == min(i + 1, t_len))


def test_one_pass_equals_original_eleven_passes(tiny_network, random_variables, tiny_config):
  """The original runs the transformer once per action token, writing each argmax token into
  the action-token buffer before the next pass; one pass gives the same tokens."""
  images, context = _episode(tiny_config.model, 4, seed=3)
  step = jax.jit(functools.partial(tiny_network.apply, method=tiny_network.infer_step))
  state = tiny_network.initial_state(2)
  for i in range(4):
    obs = {"image": images[:, i], "natural_language_embedding": context[:, i]}
    prev_state = state
    _, state, aux = step(random_variables, obs, prev_state)
  # Re-run the last step the original way, with the cache of the state before it.
  image_cache = state["context_image_tokens"]
  action_cache = np.asarray(prev_state["action_tokens"]).copy()
  t = 3
  n, a = tiny_network.tokens_per_image, tiny_network.tokens_per_action

  def transformer_logits(action_tokens):
    return np.asarray(jax.jit(functools.partial(tiny_network.apply,
                                                method=tiny_network.window_logits))(
        random_variables, image_cache, jnp.asarray(action_tokens)))

  tokens = []
  for k in range(a):
    logits = transformer_logits(action_cache)
    token = logits[:, t * (n + a) + n - 1 + k].argmax(-1)
    action_cache[:, t, k] = token
    tokens.append(token)
  np.testing.assert_array_equal(np.stack(tokens, -1), np.asarray(aux["action_tokens"]))


def test_batch_of_n_equals_n_single_runs(tiny_network, random_variables, tiny_config):
  images, context = _episode(tiny_config.model, 1, seed=4)
  step = jax.jit(functools.partial(tiny_network.apply, method=tiny_network.infer_step))
  obs = {"image": images[:, 0], "natural_language_embedding": context[:, 0]}
  _, _, batched = step(random_variables, obs, tiny_network.initial_state(2))
  for b in range(2):
    single_obs = jax.tree_util.tree_map(lambda x: x[b:b + 1], obs)
    _, _, single = step(random_variables, single_obs, tiny_network.initial_state(1))
    np.testing.assert_allclose(np.asarray(single["action_logits"])[0],
                               np.asarray(batched["action_logits"])[b], rtol=1e-4, atol=1e-4)


def test_vmap_over_an_extra_axis(tiny_network, random_variables, tiny_config):
  images, context = _episode(tiny_config.model, 6, seed=6)
  obs = {"image": images[None].repeat(2, 0), "natural_language_embedding": context[None].repeat(2, 0)}
  actions = models.dummy_actions(tiny_network, 2, 6)
  f = jax.jit(jax.vmap(lambda o: tiny_network.apply(random_variables, o, actions)["action_logits"]))
  out = np.asarray(f(obs))
  np.testing.assert_allclose(out[0], out[1], rtol=1e-5, atol=1e-5)


def test_bfloat16_close_to_float32(tiny_config, random_variables):
  f32 = models.build_network(tiny_config.model)
  bf16 = models.build_network(tiny_config.model, dtype=jnp.bfloat16)
  images, context = _episode(tiny_config.model, 6, seed=7)
  a = _eval_window_logits(f32, random_variables, images, context)
  b = _eval_window_logits(bf16, random_variables, images, context)
  rel = np.linalg.norm(a - b) / np.linalg.norm(a)
  assert rel < 3e-2, rel


def test_training_mode_uses_crop_and_dropout_rngs(tiny_network, random_variables, tiny_config):
  images, context = _episode(tiny_config.model, 6, seed=8)
  obs = {"image": images, "natural_language_embedding": context}
  actions = models.dummy_actions(tiny_network, 2, 6)
  train = jax.jit(lambda v, r: tiny_network.apply(
      v, obs, actions, train=True, rngs={"dropout": r, "crop": r}, mutable=["batch_stats"]))
  (out_a, upd), (out_b, _) = train(random_variables, jax.random.PRNGKey(0)), train(
      random_variables, jax.random.PRNGKey(1))
  assert not np.allclose(np.asarray(out_a["action_logits"]), np.asarray(out_b["action_logits"]))
  assert "batch_stats" in upd


def test_batch_norm_momentum_reaches_the_efficientnet(tiny_network, random_variables,
                                                      tiny_config):
  """moving' = m * moving + (1 - m) * batch statistic, so (moving' - moving) / (1 - m) is the
  same for two momenta on the same batch."""
  images, context = _episode(tiny_config.model, 6, seed=9)
  obs = {"image": images, "natural_language_embedding": context}
  actions = models.dummy_actions(tiny_network, 2, 6)
  path = ("image_tokenizer", "tokenizer", "net", "stem_bn", "mean")

  def stem_mean_update(network):
    key = jax.random.PRNGKey(3)
    _, updates = jax.jit(lambda v: network.apply(
        v, obs, actions, train=True, rngs={"dropout": key, "crop": key},
        mutable=["batch_stats"]))(random_variables)
    leaf = updates["batch_stats"]
    for name in path:
      leaf = leaf[name]
    return np.asarray(leaf)

  old = random_variables["batch_stats"]
  for name in path:
    old = old[name]
  old = np.asarray(old)
  assert tiny_network.batch_norm_momentum == 0.99
  slow = (stem_mean_update(tiny_network) - old) / 0.01
  fast = (stem_mean_update(tiny_network.clone(batch_norm_momentum=0.9)) - old) / 0.1
  assert np.max(np.abs(slow)) > 1e-3
  np.testing.assert_allclose(fast, slow, rtol=1e-3, atol=1e-4)


def test_input_errors(tiny_network, random_variables, tiny_config):
  images, context = _episode(tiny_config.model, 5)
  actions = models.dummy_actions(tiny_network, 2, 5)
  with pytest.raises(ValueError, match="time_sequence_length"):
    tiny_network.apply(random_variables, {"image": images, "natural_language_embedding": context},
                       actions)
  with pytest.raises(KeyError, match="natural_language_embedding"):
    tiny_network.apply(random_variables, {"image": images}, actions)


def test_advance_window_and_next_state_follow_a_sliding_window():
  """The window helper against a list of the last T frames: frame i sits in slot
  min(i, T - 1); action tokens move with their frames; seq_idx is capped at T."""
  t_len, n, c, a = 3, 2, 1, 2
  state = {"context_image_tokens": jnp.zeros((1, t_len, n, c)),
           "action_tokens": jnp.zeros((1, t_len, a), jnp.int32),
           "seq_idx": jnp.zeros((1,), jnp.int32)}
  frames, tokens = [], []  # the reference: every frame and its step's tokens so far
  for i in range(5):
    window = advance_window(state, jnp.full((1, 1, n, c), 10.0 + i))
    slot = min(i, t_len - 1)
    assert int(window.time_step[0]) == slot
    np.testing.assert_array_equal(np.asarray(window.slot[0]), np.arange(t_len) == slot)
    frames.append(10.0 + i)
    kept = frames[-t_len:]
    np.testing.assert_array_equal(np.asarray(window.image_tokens)[0, :len(kept), 0, 0], kept)
    earlier = np.asarray(tokens[len(tokens) - (len(kept) - 1):]).reshape(-1, a)
    np.testing.assert_array_equal(np.asarray(window.action_tokens)[0, :len(kept) - 1], earlier)
    step_tokens = jnp.asarray([[i, 100 + i]], jnp.int32)
    state = next_state(window, step_tokens)
    tokens.append([i, 100 + i])
    np.testing.assert_array_equal(np.asarray(state["action_tokens"])[0, :len(kept)],
                                  tokens[-len(kept):])
    assert int(state["seq_idx"][0]) == min(i + 1, t_len)


def test_per_token_decoding_equals_the_original_loop(tiny_network, random_variables,
                                                     tiny_config):
  """infer_step(per_token=True) (``decode_per_token``) against the original's loop written
  out here: pass k reads token k with tokens 0..k-1 of the step in its slot; and both give
  what one pass gives."""
  images, context = _episode(tiny_config.model, 3, seed=9)
  step = jax.jit(functools.partial(tiny_network.apply, method=tiny_network.infer_step),
                 static_argnames="per_token")
  window_logits = jax.jit(functools.partial(tiny_network.apply,
                                            method=tiny_network.window_logits))
  n, a = tiny_network.tokens_per_image, tiny_network.tokens_per_action
  state = tiny_network.initial_state(2)
  for i in range(3):
    obs = {"image": images[:, i], "natural_language_embedding": context[:, i]}
    _, one_state, one = step(random_variables, obs, state)
    _, seq_state, seq = step(random_variables, obs, state, per_token=True)
    buffer = np.asarray(one_state["action_tokens"]).copy()
    buffer[:, i] = 0
    want = []
    for k in range(a):
      logits = np.asarray(window_logits(random_variables, one_state["context_image_tokens"],
                                        jnp.asarray(buffer)))
      buffer[:, i, k] = logits[:, i * (n + a) + n - 1 + k].argmax(-1)
      want.append(buffer[:, i, k].copy())
    np.testing.assert_array_equal(np.asarray(seq["action_tokens"]), np.stack(want, -1))
    np.testing.assert_array_equal(np.asarray(seq["action_tokens"]),
                                  np.asarray(one["action_tokens"]))
    np.testing.assert_allclose(np.asarray(seq["action_logits"]),
                               np.asarray(one["action_logits"]), rtol=1e-5, atol=1e-5)
    for key in one_state:
      np.testing.assert_array_equal(np.asarray(seq_state[key]), np.asarray(one_state[key]))
    state = one_state


def test_autoregressive_field_needs_per_token_decoding(tiny_config, tiny_variables):
  network = models.build_network(tiny_config.model, autoregressive_actions=True)
  np.testing.assert_array_equal(network.attention_mask(),
                                np.tril(np.ones((network.num_tokens,) * 2, np.int32)))
  obs = {"image": jnp.zeros((1, tiny_config.model.image_height, tiny_config.model.image_width,
                             3), jnp.uint8),
         "natural_language_embedding": jnp.zeros((1, 512), jnp.float32)}
  with pytest.raises(ValueError, match="per_token=False.*autoregressive_actions"):
    network.apply(tiny_variables, obs, network.initial_state(1), per_token=False,
                  method=network.infer_step)
