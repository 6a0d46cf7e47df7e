"""EpisodeRunner's scan length, argument checks and batching of episodes over worlds (its
batched rollouts run end to end in test_core.py)."""

import dataclasses
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotics_transformer.evaluation import agents
from robotics_transformer.evaluation import runner as runner_lib
from robotics_transformer.evaluation.runner import (EpisodeRunner, episode_reset_keys,
                                                    episode_steps)
from robotics_transformer.sim.tasks import STEP_LIMITS, Skill, Task


def _env():
  tasks = [Task(Skill.PICK, "coke can"), Task(Skill.PLACE_INTO, "sponge", "white bowl"),
           Task(Skill.OPEN_DRAWER, "top")]
  return types.SimpleNamespace(tasks=tasks, table=types.SimpleNamespace(
      step_limit=jnp.asarray([STEP_LIMITS[t.skill] for t in tasks])))


def test_episode_steps():
  env = _env()
  assert episode_steps(env, [0, 2], None) == 40
  assert episode_steps(env, [1], None) == 60
  assert episode_steps(env, [0], 99) == 35       # a bound above the limits is only checked
  assert episode_steps(env, [0, 2], 40) == 40
  with pytest.raises(ValueError, match="max_steps"):
    episode_steps(env, [0], 0)


def test_a_cap_below_a_task_limit_is_refused():
  # 12 < 35 (pick) and 59 < 60 (place into): refused, naming the longest task, never cut.
  with pytest.raises(ValueError, match=r"max_steps=12 .* 40 \(open_drawer"):
    episode_steps(_env(), [0, 2], 12)
  with pytest.raises(ValueError, match=r"max_steps=59 .* 60 \(place_into"):
    episode_steps(_env(), [0, 1, 2], 59)


def test_episode_reset_keys_are_the_keys_the_batches_reset_with():
  rng = jax.random.key(3)
  keys = episode_reset_keys(rng, 5, 2)              # batches of 2: 2 + 2 + 1 episodes
  assert keys.shape == (5, 2)
  for b in range(3):
    k_reset = jax.random.split(jax.random.fold_in(rng, b), 3)[0]
    expected = np.asarray(jax.random.key_data(jax.random.split(k_reset, 2)))
    np.testing.assert_array_equal(keys[2 * b:2 * b + 2], expected[:len(keys[2 * b:2 * b + 2])])
  assert len({tuple(k) for k in keys.tolist()}) == 5


class _Worlds:
  """An env with only ``num_worlds`` (hashable by identity, as ClassroomEnv is)."""
  num_worlds = 2


def test_videos_need_recorded_images():
  env = _Worlds()
  runner = EpisodeRunner(env, agents.random_agent(), num_steps=3, record_images=False)
  with pytest.raises(ValueError, match="record_images"):
    runner.run([0, 0], jax.random.key(0), video_episodes=[1])


def test_a_short_last_batch_is_padded_with_its_first_task_and_the_padding_dropped(monkeypatch):
  # 5 episodes on 2 worlds: batches [a, b], [c, d], [e] -> the env sees [e, e] last and the
  # runner returns 5 outcomes. A fake env and rollout stand in for MuJoCo: each world's
  # "outcome" is its task id and its reset key, so the order and the padding show.
  seen = []

  class Env:
    num_worlds = 2

    def reset(self, keys, task_ids):
      return types.SimpleNamespace(task_id=task_ids, key=jax.random.key_data(keys)[:, 0])

  def rollout(env, act, agent_state, initial, rng, num_steps, record_images):
    trajectory = {"active": jnp.ones((num_steps, env.num_worlds), bool)}
    return initial, agent_state, trajectory

  def outcomes(env, initial, final):
    jax.debug.callback(lambda ids: seen.append(np.asarray(ids).tolist()), final.task_id)
    return {"success": final.task_id % 2 == 1, "task": final.task_id, "key": final.key}

  monkeypatch.setattr(runner_lib.rollout_lib, "rollout", rollout)
  monkeypatch.setattr(runner_lib, "episode_outcomes", outcomes)
  runner = EpisodeRunner(Env(), agents.random_agent(), num_steps=4)
  task_ids = [3, 1, 4, 2, 7]
  rng = jax.random.key(5)
  out, videos = runner.run(task_ids, rng)
  assert seen == [[3, 1], [4, 2], [7, 7]]
  assert out["task"].tolist() == task_ids
  assert out["success"].tolist() == [True, True, False, False, True]
  assert out["length"].tolist() == [4] * 5
  # Episode i keeps the reset key episode_reset_keys lists for it, the padded world's dropped.
  np.testing.assert_array_equal(out["key"], episode_reset_keys(rng, 5, 2)[:, 0])
  assert out["task_id"].tolist() == task_ids and videos == {}


def test_a_later_checkpoint_of_the_same_agent_reuses_the_compiled_rollout(monkeypatch):
  # The fake rollout's Python body runs only while JAX traces, so `traces` counts compiles;
  # its "outcome" is the agent's action, which shows which parameters each run used.
  traces = []

  class Env(_Worlds):
    def reset(self, keys, task_ids):
      return types.SimpleNamespace(task_id=task_ids)

  def rollout(env, act, agent_state, initial, rng, num_steps, record_images):
    traces.append(num_steps)
    action, agent_state = act(agent_state, initial, rng)
    final = types.SimpleNamespace(task_id=initial.task_id, x=action["x"])
    return final, agent_state, {"active": jnp.ones((num_steps, env.num_worlds), bool)}

  monkeypatch.setattr(runner_lib.rollout_lib, "rollout", rollout)
  monkeypatch.setattr(runner_lib, "episode_outcomes",
                      lambda env, initial, final: {"x": final.x})
  agent = agents.Agent("scaled", {"w": jnp.float32(1.0)}, lambda params, env_state, rng: (),
                       lambda params, state, env_state, rng: (
                           {"x": params["w"] * jnp.ones(env_state.task_id.shape)}, state))
  env = Env()
  first, _ = EpisodeRunner(env, agent, num_steps=4).run([0, 1], jax.random.key(0))
  later = dataclasses.replace(agent, params={"w": jnp.float32(3.0)})
  second, _ = EpisodeRunner(env, later, num_steps=4).run([0, 1], jax.random.key(0))
  assert first["x"].tolist() == [1.0, 1.0] and second["x"].tolist() == [3.0, 3.0]
  assert traces == [4]                                 # one compile for both checkpoints
  # Anything else in the key compiles anew: the step count, the env, the agent's functions.
  EpisodeRunner(env, later, num_steps=5).run([0], jax.random.key(0))
  env_2 = Env()
  EpisodeRunner(env_2, later, num_steps=5).run([0], jax.random.key(0))
  other = agents.Agent("other", later.params, agent.init, lambda params, state, env_state, rng: (
      {"x": -params["w"] * jnp.ones(env_state.task_id.shape)}, state))
  out, _ = EpisodeRunner(env_2, other, num_steps=5).run([0], jax.random.key(0))
  assert traces == [4, 5, 5, 5] and out["x"].tolist() == [-3.0]
