"""RT1ActionTokenizer against the original's formula (rt1_architecture.md, "Action tokenizer")."""

import math

import numpy as np
import pytest

from robotics_transformer import specs
from robotics_transformer.tokenizers.action_tokenizer import RT1ActionTokenizer

VOCAB = 256


def formula_token(a, lo, hi, vocab=VOCAB):
  """token = int32(((clip(a) - min) / (max - min)) * (vocab - 1)), in float32, truncating."""
  a = np.clip(np.float32(a), np.float32(lo), np.float32(hi))
  x = (a - np.float32(lo)) / (np.float32(hi) - np.float32(lo)) * np.float32(vocab - 1)
  return int(math.trunc(float(np.float32(x))))


@pytest.fixture
def tokenizer():
  return RT1ActionTokenizer(specs.rt1_action_spec(), VOCAB, specs.RT1_ACTION_ORDER)


def make_action(world=(0.0, 0.0, 0.0), terminate=1):
  one_hot = np.zeros(3, np.int32)
  one_hot[terminate] = 1
  return {
      "terminate_episode": one_hot[None],
      "world_vector": np.asarray(world, np.float32)[None],
      "rotation_delta": np.zeros((1, 3), np.float32),
      "gripper_closedness_action": np.zeros((1, 1), np.float32),
      "base_displacement_vertical_rotation": np.zeros((1, 1), np.float32),
      "base_displacement_vector": np.zeros((1, 2), np.float32),
  }


def test_tokens_per_action_and_order(tokenizer):
  assert tokenizer.tokens_per_action == 11
  assert tokenizer.action_order == specs.RT1_ACTION_ORDER


@pytest.mark.parametrize("value", [
    -1.0, 1.0, np.nextafter(np.float32(1.0), np.float32(0.0)), 0.0, 0.3, -0.77, 2.5, -3.0,
    np.float32(1.0) - np.float32(1.0) / 255])
def test_float_dims_match_formula(tokenizer, value):
  tokens = np.asarray(tokenizer.tokenize(make_action(world=(value, -value, 0.5))))
  assert tokens.dtype == np.int32 and tokens.shape == (1, 11)
  assert tokens[0, 1] == formula_token(value, -1, 1)
  assert tokens[0, 2] == formula_token(-value, -1, 1)
  assert tokens[0, 3] == formula_token(0.5, -1, 1)


def test_edge_values(tokenizer):
  def world_token(v):
    return int(np.asarray(tokenizer.tokenize(make_action(world=(v, 0, 0))))[0, 1])
  assert world_token(-1.0) == 0
  assert world_token(1.0) == VOCAB - 1
  # Just below max lands in the previous bin (1 - 1e-5: 254.9987 before truncation). The
  # float32 neighbour of 1.0 itself rounds to 255.0 in float32, as in the original.
  assert world_token(1.0 - 1e-5) == VOCAB - 2
  assert world_token(float(np.nextafter(np.float32(1.0), np.float32(0.0)))) == VOCAB - 1
  assert world_token(7.0) == VOCAB - 1   # clipped
  assert world_token(-7.0) == 0


def test_rotation_bounds_use_spec(tokenizer):
  action = make_action()
  action["rotation_delta"] = np.asarray([[-math.pi / 2, 0.0, math.pi / 2]], np.float32)
  tokens = np.asarray(tokenizer.tokenize(action))[0, 4:7]
  assert tokens.tolist() == [0, formula_token(0.0, -1.5707964, 1.5707964), 255]


def test_discrete_token_is_argmax(tokenizer):
  for cls in range(3):
    assert int(np.asarray(tokenizer.tokenize(make_action(terminate=cls)))[0, 0]) == cls


def test_detokenize_formula_and_out_of_range_class(tokenizer):
  tokens = np.arange(11, dtype=np.int32)[None] * 20
  tokens[0, 0] = 7  # not a class of the 3-way one-hot -> class 0
  action = tokenizer.detokenize(tokens)
  np.testing.assert_array_equal(np.asarray(action["terminate_episode"]), [[1, 0, 0]])
  expected = tokens[0, 1:4] / 255.0 * 2.0 - 1.0
  np.testing.assert_allclose(np.asarray(action["world_vector"])[0], expected, rtol=1e-6)
  lo, hi = -3.1415927, 3.1415927
  np.testing.assert_allclose(
      np.asarray(action["base_displacement_vertical_rotation"])[0, 0],
      tokens[0, 8] / 255.0 * (hi - lo) + lo, rtol=1e-6)


def test_round_trip_within_one_bin(tokenizer):
  rng = np.random.default_rng(0)
  action = make_action()
  action["world_vector"] = rng.uniform(-1, 1, (1, 3)).astype(np.float32)
  back = tokenizer.detokenize(tokenizer.tokenize(action))
  err = np.abs(np.asarray(back["world_vector"]) - action["world_vector"])
  assert np.all(err <= 2.0 / 255 + 1e-6)


def test_batch_dims(tokenizer):
  action = {k: np.broadcast_to(v, (4, 6) + v.shape[1:]) for k, v in make_action().items()}
  assert tokenizer.tokenize(action).shape == (4, 6, 11)
  assert tokenizer.detokenize(np.zeros((4, 6, 11), np.int32))["world_vector"].shape == (4, 6, 3)


def test_errors(tokenizer):
  action = make_action()
  action["world_vector"] = np.asarray([[np.nan, 0, 0]], np.float32)
  with pytest.raises(ValueError, match="world_vector.*NaN"):
    tokenizer.tokenize(action)
  action = make_action()
  action["terminate_episode"] = np.asarray([[1, 1, 0]], np.int32)
  with pytest.raises(ValueError, match="one-hot"):
    tokenizer.tokenize(action)
  action = make_action()
  del action["rotation_delta"]
  with pytest.raises(KeyError, match="rotation_delta"):
    tokenizer.tokenize(action)
  action = make_action()
  action["world_vector"] = np.zeros((1, 2), np.float32)
  with pytest.raises(ValueError, match=r"world_vector.*\[\.\.\., 3\]"):
    tokenizer.tokenize(action)
  with pytest.raises(ValueError, match="expected shape"):
    tokenizer.detokenize(np.zeros((1, 10), np.int32))


def test_constructor_errors():
  spec = specs.rt1_action_spec()
  with pytest.raises(ValueError, match="not in action_spec"):
    RT1ActionTokenizer(spec, VOCAB, list(specs.RT1_ACTION_ORDER) + ["gripper"])
  with pytest.raises(ValueError, match="exactly once"):
    RT1ActionTokenizer(spec, VOCAB, specs.RT1_ACTION_ORDER[:-1])
  bad = dict(spec)
  bad["world_vector"] = specs.BoundedArraySpec((3, 1), np.float32, "w", -1.0, 1.0)
  with pytest.raises(ValueError, match="rank 1"):
    RT1ActionTokenizer(bad, VOCAB)


# --- float decoding rules -------------------------------------------------------------------

def _world_values(tok, tokens):
  """world_vector[0] decoded from world tokens ``tokens`` (other tokens mid-range)."""
  grid = np.full((len(tokens), 11), 127, np.int32)
  grid[:, 0] = 1
  grid[:, 1] = tokens
  return np.asarray(tok.detokenize(grid)["world_vector"])[:, 0]


def test_lower_edge_is_the_original_formula_and_default(tokenizer):
  assert tokenizer.float_decoding == "bin_lower_edge"
  tokens = np.arange(VOCAB)
  expected = tokens / (VOCAB - 1) * 2.0 - 1.0
  np.testing.assert_allclose(_world_values(tokenizer, tokens), expected, atol=2e-7)
  # The "no motion" token drifts by half a bin: -1/255.
  assert _world_values(tokenizer, [127])[0] == pytest.approx(-1 / 255, abs=1e-7)


def test_bin_centre_decodes_the_middle_of_each_bin():
  tok = RT1ActionTokenizer(specs.rt1_action_spec(), VOCAB, specs.RT1_ACTION_ORDER,
                           float_decoding="bin_centre")
  tokens = np.arange(VOCAB)
  values = _world_values(tok, tokens)
  # Bin k holds [lo + k w, lo + (k + 1) w) with w = 2 / 255; its centre is lo + (k + 0.5) w.
  centre = -1.0 + (tokens + 0.5) * 2.0 / 255.0
  np.testing.assert_allclose(values[:-1], centre[:-1], atol=1e-6)
  assert values[-1] == 1.0                      # the top token holds only a == max: clipped
  assert values[127] == pytest.approx(0.0, abs=1e-6)
  # Re-tokenizing a decoded value gives its token back (the centre lies inside its bin).
  again = np.asarray(tok.tokenize(make_action(world=(0.0, 0.0, 0.0))))[0, 1]
  assert again == 127


def test_bin_centre_round_trip_has_no_mean_drift():
  rng = np.random.default_rng(0)
  values = rng.uniform(-1, 1, 20_000).astype(np.float32)
  errors = {}
  for rule in ("bin_lower_edge", "bin_centre"):
    tok = RT1ActionTokenizer(specs.rt1_action_spec(), VOCAB, specs.RT1_ACTION_ORDER,
                             float_decoding=rule)
    action = make_action()
    action = {k: np.repeat(v, len(values), axis=0) for k, v in action.items()}
    action["world_vector"] = np.stack([values, values, values], -1)
    decoded = np.asarray(tok.detokenize(tok.tokenize(action))["world_vector"])[:, 0]
    errors[rule] = decoded - values
  half_bin = 1.0 / 255
  # Truncation then the lower edge: always below, by half a bin on average.
  assert np.all(errors["bin_lower_edge"] <= 1e-6)
  assert np.mean(errors["bin_lower_edge"]) == pytest.approx(-half_bin, rel=0.02)
  # Centre: within half a bin either way, mean ~0.
  assert np.max(np.abs(errors["bin_centre"])) <= half_bin + 1e-6
  assert abs(np.mean(errors["bin_centre"])) < 0.02 * half_bin


def test_unknown_float_decoding_is_refused():
  with pytest.raises(ValueError, match="float_decoding"):
    RT1ActionTokenizer(specs.rt1_action_spec(), VOCAB, float_decoding="centre")


# --- closed loop: expert actions replayed through the tokenizer ---------------------------

@pytest.mark.slow
def test_replay_through_the_tokenizer_succeeds_as_often_as_the_raw_replay():
  """One expert episode per skill, then the same reset states driven open loop by the
  recorded actions: raw, and tokenized then detokenized under each float decoding. Bin
  centres must lose no episode the raw replay keeps; the lower edge drifts (-0.0039 per step
  of world_vector, -0.0062 rad of rotation) and loses some."""
  import jax
  from sim_testing import skill_env
  from robotics_transformer.sim.experts import ScriptedExpert
  from robotics_transformer.sim.rollout import rollout
  from robotics_transformer.sim.tasks import STEP_LIMITS

  env = skill_env()
  n = env.num_worlds
  steps = max(STEP_LIMITS.values())
  expert = ScriptedExpert(env)
  task_ids = np.arange(n, dtype=np.int32)

  @jax.jit
  def record(key):
    start = env.reset(key, task_ids)
    final, _, trajectory = rollout(env, expert.act, expert.init(start, key), start, key, steps,
                                   record_images=False)
    return final.success, trajectory["action"]

  @jax.jit
  def replay(key, recorded):
    start = env.reset(key, task_ids)
    act = lambda t, s, r: (jax.tree_util.tree_map(lambda a: a[t], recorded), t + 1)  # noqa: E731
    final, _, _ = rollout(env, act, 0, start, key, steps, record_images=False)
    return final.success

  key = jax.random.key(21)
  expert_success, actions = jax.device_get(record(key))
  successes = {"raw": replay(key, actions)}
  for rule in ("bin_centre", "bin_lower_edge"):
    tok = RT1ActionTokenizer(specs.rt1_action_spec(), VOCAB, specs.RT1_ACTION_ORDER,
                             float_decoding=rule)
    successes[rule] = replay(key, tok.detokenize(tok.tokenize(actions)))
  counts = {k: int(np.sum(v)) for k, v in successes.items()}
  print("replay successes of", n, "episodes:", counts, "expert:", int(expert_success.sum()))
  assert counts["raw"] >= n - 1
  assert counts["bin_centre"] >= counts["raw"]
