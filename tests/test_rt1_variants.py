"""RT-1's auto-regressive and continuous-action variants: fed-back tokens, causal mask,
sequential decoding equal to teacher forcing, continuous inference equal to the training call."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from baseline_testing import (FRAMES, actions_from_tokens, random_inputs, random_variables,
                              small_network)


def _setup(row):
  network, m = small_network(row)
  variables = random_variables(network, m, bias_low_bins=True)
  call = jax.jit(lambda v, o, a: network.apply(v, o, a, train=False))
  infer = jax.jit(lambda v, o, s: network.apply(v, o, s, method="infer_step"))
  return network, m, variables, call, infer


def _run_episode(network, variables, infer, obs):
  state, steps = network.initial_state(obs["image"].shape[0]), []
  for t in range(obs["image"].shape[1]):
    actions, state, aux = infer(variables, jax.tree_util.tree_map(lambda x: x[:, t], obs), state)
    steps.append((actions, aux))
  return steps, state


@pytest.fixture(scope="module")
def autoregressive():
  return _setup("autoregressive_actions")


def test_autoregressive_mask_and_token_count(autoregressive):
  network = autoregressive[0]
  assert network.tokens_per_action == 4
  np.testing.assert_array_equal(network.attention_mask(),
                                np.tril(np.ones((network.num_tokens,) * 2, np.int32)))


def test_autoregressive_tokens_depend_on_fed_back_tokens(autoregressive):
  _, m, variables, call, _ = autoregressive
  obs, actions = random_inputs(m, 1, FRAMES)
  # Element 1: element 0 with the last step's world_vector[0] (token 1) changed.
  changed = dict(actions, world_vector=actions["world_vector"].at[:, -1, 0].set(
      -actions["world_vector"][:, -1, 0]))
  batch = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x]), obs)
  acts = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), actions, changed)
  logits = np.asarray(call(variables, batch, acts)["action_logits"])  # [2, T, 4, V]
  np.testing.assert_allclose(logits[1, :, :2], logits[0, :, :2], atol=1e-5)  # tokens <= 1
  np.testing.assert_allclose(logits[1, :-1], logits[0, :-1], atol=1e-5)  # earlier steps
  assert not np.allclose(logits[1, -1, 2:], logits[0, -1, 2:], atol=1e-4)  # tokens > 1


def test_autoregressive_decoding_equals_teacher_forcing(autoregressive):
  network, m, variables, call, infer = autoregressive
  obs, _ = random_inputs(m, 2, FRAMES, seed=2)
  steps, state = _run_episode(network, variables, infer, obs)
  tokens = np.stack([np.asarray(aux["action_tokens"]) for _, aux in steps], axis=1)
  np.testing.assert_array_equal(state["action_tokens"], tokens)
  out = call(variables, obs, actions_from_tokens(tokens))
  np.testing.assert_array_equal(out["action_labels"], tokens)
  np.testing.assert_array_equal(out["predicted_tokens"], tokens)
  decoded = np.stack([np.asarray(aux["action_logits"]) for _, aux in steps], axis=1)
  np.testing.assert_allclose(decoded, out["action_logits"], atol=1e-4)


def test_continuous_inference_equals_training_call():
  network, m, variables, call, infer = _setup("continuous_actions")
  obs, actions = random_inputs(m, 2, FRAMES, seed=4)
  out = call(variables, obs, actions)
  assert "action_logits" not in out and out["action_loss"].shape == (2, FRAMES)
  assert out["action_mean"].shape == (2, FRAMES, 3)
  steps, state = _run_episode(network, variables, infer, obs)
  # Random weights give means of magnitude ~100, where float32 steps are ~1e-5: the two
  # programs (one frame vs six) may round differently by an ulp or two.
  for t, (step_actions, aux) in enumerate(steps):
    np.testing.assert_allclose(aux["action_mean"], out["action_mean"][:, t], atol=1e-5,
                               rtol=1e-6)
  np.testing.assert_allclose(step_actions["world_vector"], out["actions"]["world_vector"],
                             atol=1e-5, rtol=1e-6)
  np.testing.assert_array_equal(state["action_tokens"][:, -1], aux["action_tokens"])
  np.testing.assert_array_equal(out["predicted_tokens"][:, -1],
                                network.action_tokenizer.tokenize(out["actions"]))
