"""The batched env: shapes, determinism, frozen finished worlds, action validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sim_testing
from robotics_transformer.sim import objects, robot
from robotics_transformer.sim.env import EnvConfig


@pytest.fixture(scope="module")
def env():
  return sim_testing.small_env()


@pytest.fixture(scope="module")
def start(env):
  return env.reset(jax.random.key(0), jnp.arange(2))


def _tcp(env, state):
  return np.asarray(env.privileged(state).tcp_pos)


def test_reset_observation(env, start):
  obs = start.observation
  assert obs["image"].shape == (2, sim_testing.HEIGHT, sim_testing.WIDTH, 3)
  assert obs["image"].dtype == jnp.uint8
  np.testing.assert_array_equal(obs["natural_language_embedding"], env.embeddings)
  assert not bool(start.done.any()) and int(start.step.max()) == 0
  assert np.asarray(obs["image"]).std() > 5   # a real picture, not a constant
  # The new-kitchen world's counter is granite: its image differs in colour statistics.
  assert not np.allclose(np.asarray(obs["image"][0]).mean((0, 1)),
                         np.asarray(obs["image"][1]).mean((0, 1)), atol=2)


def test_reset_is_reproducible(env, start):
  again = env.reset(jax.random.key(0), jnp.arange(2))
  np.testing.assert_array_equal(again.image, start.image)
  np.testing.assert_array_equal(again.data.qpos, start.data.qpos)
  other = env.reset(jax.random.key(1), jnp.arange(2))
  assert not np.allclose(other.data.qpos, start.data.qpos)
  # Per-world keys: world 0 keyed like world 0 of the split key gives the same scene.
  keys = env.world_keys(jax.random.key(0))
  by_keys = env.reset(keys, jnp.arange(2))
  np.testing.assert_array_equal(by_keys.data.qpos, start.data.qpos)


def test_zero_action_holds_still_and_counts_steps(env, start):
  state = env.step(start, robot.zero_action(2))
  state = env.step(state, robot.zero_action(2))
  assert np.asarray(state.step).tolist() == [2, 2]
  np.testing.assert_allclose(_tcp(env, state), _tcp(env, start), atol=5e-3)
  present = np.asarray(start.setup.present)
  moved = np.abs(np.asarray(env.privileged(state).object_pos - env.privileged(start).object_pos))
  assert moved[present].max() < 5e-3


def test_world_action_moves_the_hand_in_the_base_frame(env, start):
  action = robot.zero_action(2)
  action["world_vector"] = jnp.asarray([[0.0, 0.0, 1.0], [0.0, 0.0, -0.5]])
  state = env.step(start, action)
  dz = _tcp(env, state)[:, 2] - _tcp(env, start)[:, 2]
  np.testing.assert_allclose(dz, [robot.HAND_STEP, -0.5 * robot.HAND_STEP], atol=0.01)


def test_terminate_freezes_the_world(env, start):
  action = robot.zero_action(2)
  action["terminate_episode"] = jnp.asarray([[1, 0, 0], [0, 1, 0]], jnp.int32)
  action["world_vector"] = jnp.ones((2, 3))
  state = env.step(start, action)
  assert np.asarray(state.done).tolist() == [True, False]
  assert np.asarray(state.terminated).tolist() == [True, False]
  assert np.asarray(state.step).tolist() == [0, 1]
  # The terminate action moved nothing: the world settled with its controls held (the hand
  # stays where it was) ...
  np.testing.assert_allclose(_tcp(env, state)[0], _tcp(env, start)[0], atol=2e-3)
  # ... and then stays frozen.
  later = env.step(state, robot.zero_action(2))
  np.testing.assert_array_equal(later.data.qpos[0], state.data.qpos[0])
  # Picking was not done, so the terminated pick episode failed.
  assert not bool(later.success[0])


def test_a_terminated_world_settles_before_it_is_judged(env, start):
  # Lift the coke can 3 cm into the air, then terminate at once: the can must have landed
  # (back at its resting height, nearly still) in the state the episode is judged on.
  coke = objects.object_index("coke can")
  adr = env.index.object_qpos_adr[coke] + 2
  raised = start.replace(data=start.data.replace(qpos=start.data.qpos.at[:, adr].add(0.03)))
  action = robot.zero_action(2)
  action["terminate_episode"] = jnp.asarray([[1, 0, 0], [1, 0, 0]], jnp.int32)
  state = env.step(raised, action)
  view = env.privileged(state)
  rest_z = np.asarray(env.privileged(start).object_pos[0, coke, 2])
  assert abs(float(view.object_pos[0, coke, 2]) - rest_z) < 3e-3
  assert float(np.linalg.norm(view.object_vel[0, coke])) < 0.05


@pytest.mark.parametrize("change, error, message", [
    (lambda a: a.pop("world_vector"), KeyError, "missing keys \\['world_vector'\\]"),
    (lambda a: a.update(gripper=jnp.zeros((2, 1))), KeyError, "unknown keys \\['gripper'\\]"),
    (lambda a: a.update(rotation_delta=jnp.zeros((2, 4))), ValueError, "expected shape"),
    (lambda a: a.update(world_vector=jnp.asarray([[0.0, 0.0, 0.0], [jnp.nan, 0.0, 0.0]])),
     ValueError, "NaN or Inf in worlds \\[1\\]"),
])
def test_bad_actions_raise(env, start, change, error, message):
  action = robot.zero_action(2)
  change(action)
  with pytest.raises(error, match=message):
    env.step(start, action)


def test_bad_reset_inputs(env):
  with pytest.raises(ValueError, match="task_ids: expected shape \\(2,\\)"):
    env.reset(jax.random.key(0), jnp.arange(3))
  with pytest.raises(ValueError, match="rng: expected one key or 2 keys"):
    env.reset(jax.random.split(jax.random.key(0), 3), jnp.arange(2))
  with pytest.raises(ValueError, match="not in this environment's task list"):
    env.task_ids(["pick apple"])
  assert env.task_ids(["open the top drawer"]).tolist() == [1]


def test_config_substeps():
  assert EnvConfig(control_hz=3.0).substeps == 20
  assert EnvConfig(control_hz=6.0).substeps == 10
