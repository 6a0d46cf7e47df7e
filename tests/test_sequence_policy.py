"""SequencePolicy / load_policy: cached stepping against fresh full-window training calls,
batch independence, the saved-directory round trip, image resizing and input errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robotics_transformer
from robotics_transformer import models
from robotics_transformer.checkpoints import policy_format
from robotics_transformer.sequence_agent.sequence_policy import (SequencePolicy, clip_to_spec,
                                                                 load_policy,
                                                                 resize_images)


@pytest.fixture(scope="module")
def variables(tiny_variables):
  """Tiny variables with FiLM/projection layers perturbed so the instruction matters."""
  rng = np.random.default_rng(11)

  def perturb(path, leaf):
    name = jax.tree_util.keystr(path)
    if "film" in name or "projection" in name:
      return jnp.asarray(rng.normal(size=leaf.shape) * 0.02, leaf.dtype)
    return leaf
  return {"params": jax.tree_util.tree_map_with_path(perturb, tiny_variables["params"]),
          "batch_stats": tiny_variables["batch_stats"]}


@pytest.fixture(scope="module")
def saved_policy_dir(tmp_path_factory, tiny_config, variables):
  out = tmp_path_factory.mktemp("policy") / "tiny_policy"
  policy_format.save_policy(str(out), tiny_config, variables)
  return out


@pytest.fixture(scope="module")
def policy(saved_policy_dir):
  return robotics_transformer.load_policy(saved_policy_dir)


def _episode(model_config, batch, length, seed):
  rng = np.random.default_rng(seed)
  images = rng.integers(0, 256, (batch, length, model_config.image_height,
                                 model_config.image_width, 3), dtype=np.uint8)
  context = rng.normal(size=(batch, length, 512)).astype(np.float32)
  return images, context


@pytest.fixture(scope="module")
def training_call(policy):
  return jax.jit(policy.network.apply)


def _fresh_window_logits(training_call, policy, images, context, end):
  """Logits of frame ``end`` from the training call over the window ending there, computed
  from raw frames (nothing cached). Before the window is full the frame sits at slot ``end``
  and later slots hold arbitrary frames (the causal mask hides them)."""
  t_len = policy.time_sequence_length
  start = max(0, end - t_len + 1)
  idx = list(range(start, end + 1))
  idx += [0] * (t_len - len(idx))
  obs = {"image": jnp.asarray(images[:, idx]),
         "natural_language_embedding": jnp.asarray(context[:, idx])}
  actions = models.dummy_actions(policy.network, images.shape[0], t_len)
  out = training_call(policy.variables, obs, actions)
  return np.asarray(out["action_logits"])[:, min(end, t_len - 1)]


def test_round_trip_restores_config_and_variables(policy, tiny_config, variables):
  assert policy.config.model.to_dict() == tiny_config.model.to_dict()
  assert policy.image_shape == (tiny_config.model.image_height, tiny_config.model.image_width, 3)
  flat_a = jax.tree_util.tree_leaves_with_path(policy.variables)
  flat_b = dict(jax.tree_util.tree_leaves_with_path(variables))
  assert len(flat_a) == len(flat_b)
  for path, leaf in flat_a:
    np.testing.assert_array_equal(np.asarray(leaf), np.asarray(flat_b[path]))


def test_cached_steps_equal_fresh_windows(policy, tiny_config, training_call):
  """Over an episode longer than the window (the cache rolls twice), every step's logits and
  actions equal those of a from-scratch training call over that step's window."""
  length = policy.time_sequence_length + 2
  images, context = _episode(tiny_config.model, 2, length, seed=1)
  state = policy.initial_state(2)
  tokens_seen = set()
  for i in range(length):
    obs = {"image": jnp.asarray(images[:, i]),
           "natural_language_embedding": jnp.asarray(context[:, i])}
    actions, state, info = policy.step_with_info(state, obs)
    fresh = _fresh_window_logits(training_call, policy, images, context, i)
    np.testing.assert_allclose(np.asarray(info["action_logits"]), fresh, rtol=2e-4, atol=2e-4)
    expected_tokens = fresh.argmax(-1)
    np.testing.assert_array_equal(np.asarray(info["action_tokens"]), expected_tokens)
    expected_actions = policy.network.action_tokenizer.detokenize(expected_tokens)
    for key, value in expected_actions.items():
      np.testing.assert_allclose(np.asarray(actions[key]), np.asarray(value), rtol=1e-6)
    tokens_seen.add(expected_tokens.tobytes())
  assert len(tokens_seen) > 1, "random weights gave the same tokens every step: weak test"


def test_batch_of_n_equals_n_single_runs(policy, tiny_config):
  n, length = 2, 2
  images, context = _episode(tiny_config.model, n, length, seed=2)
  batched_state = policy.initial_state(n)
  single_states = [policy.initial_state(1) for _ in range(n)]
  for i in range(length):
    obs = {"image": jnp.asarray(images[:, i]),
           "natural_language_embedding": jnp.asarray(context[:, i])}
    _, batched_state, batched = policy.step_with_info(batched_state, obs)
    for b in range(n):
      single_obs = {k: v[b:b + 1] for k, v in obs.items()}
      _, single_states[b], single = policy.step_with_info(single_states[b], single_obs)
      np.testing.assert_allclose(np.asarray(single["action_logits"])[0],
                                 np.asarray(batched["action_logits"])[b], rtol=1e-4, atol=1e-4)
      np.testing.assert_array_equal(np.asarray(single["action_tokens"])[0],
                                    np.asarray(batched["action_tokens"])[b])


def test_step_returns_the_action_spec(policy, tiny_config):
  images, context = _episode(tiny_config.model, 2, 1, seed=3)
  actions, state = policy.step(policy.initial_state(2), {
      "image": jnp.asarray(images[:, 0]), "natural_language_embedding": jnp.asarray(context[:, 0])})
  spec = policy.network.action_tokenizer.action_spec
  assert set(actions) == set(spec)
  for key, s in spec.items():
    assert actions[key].shape == (2,) + s.shape
  assert np.all(np.asarray(actions["terminate_episode"]).sum(-1) == 1)
  np.testing.assert_array_equal(np.asarray(state["seq_idx"]), [1, 1])


def test_policy_fn_resizes_the_simulator_images(policy, tiny_config):
  h, w = tiny_config.model.image_height, tiny_config.model.image_width
  rng = np.random.default_rng(4)
  big = jnp.asarray(rng.integers(0, 256, (2, 2 * h, 2 * w, 3), dtype=np.uint8))
  context = jnp.asarray(rng.normal(size=(2, 512)).astype(np.float32))
  fn = jax.jit(policy.policy_fn(image_size=(2 * h, 2 * w)))
  actions, state = fn(policy.initial_state(2), {"image": big,
                                                "natural_language_embedding": context},
                      jax.random.key(0))
  expected, expected_state = policy.step(policy.initial_state(2), {
      "image": resize_images(big, h, w), "natural_language_embedding": context})
  for key in expected:
    np.testing.assert_allclose(np.asarray(actions[key]), np.asarray(expected[key]), rtol=1e-6)
  np.testing.assert_allclose(np.asarray(state["context_image_tokens"]),
                             np.asarray(expected_state["context_image_tokens"]), atol=1e-5)
  with pytest.raises(ValueError, match="expected images of"):
    fn(policy.initial_state(2), {"image": big[:, :h, :w],
                                 "natural_language_embedding": context}, jax.random.key(0))


def test_resize_images_reference():
  # A constant image stays constant; a horizontal ramp stays a monotone ramp of the same range.
  const = jnp.full((1, 8, 10, 3), 77, jnp.uint8)
  np.testing.assert_array_equal(np.asarray(resize_images(const, 4, 5)), 77)
  ramp = jnp.asarray(np.broadcast_to(np.linspace(0, 255, 10).round().astype(np.uint8)[None, None, :, None],
                                     (1, 4, 10, 3)))
  up = np.asarray(resize_images(ramp, 4, 20))[0, 0, :, 0].astype(int)
  assert np.all(np.diff(up) >= 0) and up[0] <= 13 and up[-1] >= 242
  assert resize_images(ramp, 4, 10) is ramp


def test_input_errors(policy, tiny_config, saved_policy_dir, tmp_path):
  h, w = tiny_config.model.image_height, tiny_config.model.image_width
  state = policy.initial_state(1)
  good = {"image": jnp.zeros((1, h, w, 3), jnp.uint8),
          "natural_language_embedding": jnp.zeros((1, 512))}
  with pytest.raises(ValueError, match="policy's image size"):
    policy.step(state, {**good, "image": jnp.zeros((1, h + 1, w, 3), jnp.uint8)})
  with pytest.raises(ValueError, match="expected uint8"):
    policy.step(state, {**good, "image": jnp.zeros((1, h, w, 3), jnp.float32)})
  with pytest.raises(KeyError, match="natural_language_embedding"):
    policy.step(state, {"image": good["image"]})
  with pytest.raises(ValueError, match="the state has 2"):
    policy.step(policy.initial_state(2), good)
  with pytest.raises(ValueError, match="batch_size"):
    policy.initial_state(0)
  with pytest.raises(ValueError, match="one step"):
    load_policy(saved_policy_dir, step=5)
  with pytest.raises(FileNotFoundError, match="not a folder"):
    load_policy(tmp_path / "missing")


def test_mismatched_variables_are_rejected(tiny_config, variables):
  params = dict(variables["params"])
  params.pop("action_token_emb")
  with pytest.raises(ValueError, match="2 missing"):  # its kernel and bias
    SequencePolicy(tiny_config, {"params": params, "batch_stats": variables["batch_stats"]})
  with pytest.raises(ValueError, match="unexpected"):
    SequencePolicy(tiny_config, {"params": {"Dense_0": {"kernel": np.zeros((2, 2))}}})


def test_workdir_without_checkpoints_is_an_error(tmp_path, tiny_config):
  (tmp_path / "config.json").write_text(tiny_config.to_json())
  (tmp_path / "checkpoints").mkdir()
  with pytest.raises(FileNotFoundError):
    load_policy(tmp_path)


def test_dtype_override(tiny_config, variables):
  policy = SequencePolicy(tiny_config, variables, dtype="bfloat16")
  assert policy.network.dtype == jnp.bfloat16
  assert policy.config.model.dtype == "bfloat16" and tiny_config.model.dtype == "float32"
  with pytest.raises(ValueError, match="model.dtype"):
    SequencePolicy(tiny_config, variables, dtype="float16")


def test_clip_to_spec_clips_each_key_to_its_bounds():
  from robotics_transformer import specs
  spec = specs.rt1_action_spec()
  actions = {"world_vector": jnp.asarray([[1.5, -0.2, -3.0]]),
             "rotation_delta": jnp.asarray([[2.0, 0.0, -2.0]]), "extra": jnp.asarray([7.0])}
  out = clip_to_spec(actions, spec)
  np.testing.assert_allclose(out["world_vector"], [[1.0, -0.2, -1.0]])
  np.testing.assert_allclose(out["rotation_delta"], [[np.pi / 2, 0.0, -np.pi / 2]], rtol=1e-6)
  np.testing.assert_array_equal(out["extra"], [7.0])   # not in the spec: as it is


def test_actions_are_clipped_to_the_spec_the_network_decodes_into(tiny_config, variables):
  """RT-1-X decodes world_vector in [-2, 2] and acts there (the released behaviour): its
  policy clips to that range, not to the RT-1 robot's [-1, 1]."""
  from robotics_transformer import specs
  config = tiny_config.copy_and_resolve_references()
  config.model.world_vector_bound = 2.0
  wide = SequencePolicy(config, variables)
  np.testing.assert_array_equal(wide.action_spec["world_vector"].maximum, 2.0)
  np.testing.assert_array_equal(wide.action_spec["world_vector"].minimum, -2.0)
  for key, spec in specs.rt1_action_spec().items():
    if key != "world_vector":
      np.testing.assert_array_equal(wide.action_spec[key].minimum, spec.minimum)
      np.testing.assert_array_equal(wide.action_spec[key].maximum, spec.maximum)
  images, context = _episode(config.model, 4, 1, seed=5)
  obs = {"image": jnp.asarray(images[:, 0]), "natural_language_embedding": jnp.asarray(context[:, 0])}
  # Jitted: op by op, this apply of the tiny network takes about a minute on a 2-core CPU.
  infer = jax.jit(lambda v, o, s: wide.network.apply(v, o, s, method="infer_step"))
  raw, _, _ = infer(wide.variables, obs, wide.initial_state(4))
  assert np.max(np.abs(np.asarray(raw["world_vector"]))) > 1.0  # the case being tested
  actions, _ = wide.step(wide.initial_state(4), obs)
  np.testing.assert_allclose(np.asarray(actions["world_vector"]),
                             np.asarray(raw["world_vector"]), rtol=1e-6, atol=1e-6)


def test_variable_mismatch_names_the_policy_folder(tmp_path, tiny_config, variables):
  params = dict(variables["params"])
  params.pop("action_token_emb")
  policy_format.save_policy(str(tmp_path / "p"), tiny_config,
                            {"params": params, "batch_stats": variables["batch_stats"]})
  with pytest.raises(ValueError, match=rf"load_policy: {tmp_path / 'p'}: variables do not match"):
    load_policy(tmp_path / "p")
