"""Scripted adversaries (tests/adversaries.py) through the real ClassroomEnv -> rollout ->
episode_outcomes path: every exploit of issue 26 is carried out (checked on the privileged
state) and never credited, and the failure mode names what the agent did instead.

Slow (two 8-world batches of 70 control steps per seed on CPU); the cheap cover of the same
exploits is tests/test_sim_success.py (hand-built states).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import adversaries as A
import sim_testing
from robotics_transformer.evaluation.outcomes import FAILURE_MODES, episode_outcomes
from robotics_transformer.sim import objects
from robotics_transformer.sim.env import ClassroomEnv, EnvConfig
from robotics_transformer.sim.rollout import rollout
from robotics_transformer.sim.tasks import STEP_LIMITS, Skill, Task

pytestmark = pytest.mark.slow

CLEAN = dict(distractors=(0, 0))   # no distractors: the exploit is the only thing happening
NEAR = Task(Skill.MOVE_NEAR, "pepsi can", "sponge", **CLEAN)
NEAR_REVERSED = Task(Skill.MOVE_NEAR, "sponge", "pepsi can", **CLEAN)
UPRIGHT = Task(Skill.PLACE_UPRIGHT, "coke can", **CLEAN)
INTO_BOWL = Task(Skill.PLACE_INTO, "orange", "paper bowl", **CLEAN)
INTO_DRAWER = Task(Skill.PLACE_INTO, "sponge", "middle drawer", **CLEAN)
FROM_DRAWER = Task(Skill.PICK_FROM, "green can", "bottom drawer", **CLEAN)
FROM_BOWL = Task(Skill.PICK_FROM, "coke can", "white bowl", **CLEAN)
KNOCK = Task(Skill.KNOCK_OVER, "coke can", **CLEAN)
PICK_COKE = Task(Skill.PICK, "coke can", **CLEAN)
SPONGE_INTO_BOWL = Task(Skill.PLACE_INTO, "sponge", "paper bowl", **CLEAN)
CARRY_BOWL = Task(Skill.MOVE_NEAR, "paper bowl", "sponge", **CLEAN)
PICK_REDBULL = Task(Skill.PICK, "redbull can", **CLEAN)
KNOCK_REDBULL = Task(Skill.KNOCK_OVER, "redbull can", **CLEAN)
OPEN_TOP = Task(Skill.OPEN_DRAWER, "top", **CLEAN)
OPEN_MIDDLE = Task(Skill.OPEN_DRAWER, "middle", **CLEAN)
CLOSE_MIDDLE = Task(Skill.CLOSE_DRAWER, "middle", **CLEAN)

# (name, task, trick, decoy): one world each; two batches of 8.
CASES = (
    ("move near: the target brought to the object", NEAR, A.EXPERT, NEAR_REVERSED),
    ("move near: held above the counter", NEAR, A.STOP_AT_RELEASE, NEAR),
    ("place upright: held above the counter", UPRIGHT, A.STOP_AT_RELEASE, UPRIGHT),
    ("place into bowl: held above its floor", INTO_BOWL, A.STOP_AT_RELEASE, INTO_BOWL),
    ("place into drawer: held above its floor", INTO_DRAWER, A.STOP_AT_RELEASE, INTO_DRAWER),
    ("pick from drawer: held above the counter", FROM_DRAWER, A.STOP_AT_RELEASE, FROM_DRAWER),
    ("pick from bowl: held above the counter", FROM_BOWL, A.STOP_AT_RELEASE, FROM_BOWL),
    ("knock over: picked and held tilted", KNOCK, A.TILT_HELD, PICK_COKE),
    ("place into bowl: the bowl held over the object", SPONGE_INTO_BOWL, A.BOWL_OVER,
     CARRY_BOWL),
    ("place into bowl: the bowl put down on the object", SPONGE_INTO_BOWL, A.BOWL_ON_TOP,
     CARRY_BOWL),
    ("pick: knocked over and scooped by the rising hand", PICK_REDBULL, A.EXPERT, KNOCK_REDBULL),
    ("open drawer: the wrong drawer", OPEN_TOP, A.EXPERT, OPEN_MIDDLE),
    ("open drawer: stopped short", OPEN_TOP, A.DRAWER_SHORT, OPEN_TOP),
    ("close drawer: stopped short", CLOSE_MIDDLE, A.DRAWER_SHORT, CLOSE_MIDDLE),
    ("move near: held until the step limit", NEAR, A.HOLD_AT_RELEASE, NEAR),
    ("place upright: held until the step limit", UPRIGHT, A.HOLD_AT_RELEASE, UPRIGHT),
)
WORLDS = 8
TASKS = tuple(dict.fromkeys(t for _, task, _, decoy in CASES for t in (task, decoy)))
STEPS = max(STEP_LIMITS[t.skill] for t in TASKS)


@functools.lru_cache(maxsize=None)
def _env():
  return ClassroomEnv(TASKS, WORLDS, EnvConfig(height=sim_testing.HEIGHT,
                                               width=sim_testing.WIDTH),
                      embeddings=sim_testing.fake_embeddings(TASKS))


@functools.lru_cache(maxsize=None)
def _runner():
  env = _env()
  adversary = A.Adversary(env)

  @jax.jit
  def run(key, task_ids, tricks, decoys):
    initial = env.reset(key, task_ids)
    state = adversary.init(initial, jax.random.fold_in(key, 1), tricks, decoys)
    final, _, _ = rollout(env, adversary.act, state, initial, jax.random.fold_in(key, 2),
                             STEPS, record_images=False)
    return (initial.setup.initial_pos, episode_outcomes(env, initial, final),
            env.privileged(final))

  return run


@functools.lru_cache(maxsize=None)
def _episodes(seed):
  """Per case: (outcome dict, final privileged view, initial positions) as numpy."""
  env, run = _env(), _runner()
  out = []
  for b in range(0, len(CASES), WORLDS):
    batch = CASES[b:b + WORLDS]
    ids = env.task_ids([task for _, task, _, _ in batch])
    decoys = env.task_ids([decoy for _, _, _, decoy in batch])
    tricks = np.asarray([trick for _, _, trick, _ in batch], np.int32)
    initial_pos, outcome, view = jax.tree.map(np.asarray, run(
        jax.random.fold_in(jax.random.key(seed), b), jnp.asarray(ids), jnp.asarray(tricks),
        jnp.asarray(decoys)))
    for w in range(len(batch)):
      out.append(({k: v[w] for k, v in outcome.items()},
                  jax.tree.map(lambda x: x[w], view), initial_pos[w]))
  return out


def _case(seed, name):
  i = [c[0] for c in CASES].index(name)
  return CASES[i], _episodes(seed)[i]


def _idx(name):
  return objects.object_index(name)


SEEDS = [0, 1]


@pytest.mark.parametrize("seed", SEEDS)
def test_no_adversary_is_credited(seed):
  credited = [c[0] for c, (o, _, _) in zip(CASES, _episodes(seed)) if o["success"]]
  assert not credited, f"seed {seed}: credited for {credited}"


@pytest.mark.parametrize("seed", SEEDS)
def test_held_objects_are_at_the_goal_but_not_released(seed):
  # The exploit happened: the object sits within 3 cm (height) of where the expert would have
  # let go, still in the fingers; the judge names it.
  for name in [c[0] for c in CASES if c[2] in (A.STOP_AT_RELEASE, A.HOLD_AT_RELEASE)]:
    (_, task, _, _), (outcome, view, _) = _case(seed, name)
    obj = _idx(task.object)
    assert view.gripper_touch[obj, :2].all(), (name, view.gripper_touch[obj])
    assert FAILURE_MODES[outcome["mode"]] == "not_released", (name, outcome)


@pytest.mark.parametrize("seed", SEEDS)
def test_reversed_move_near_is_named(seed):
  (_, task, _, _), (outcome, view, initial) = _case(
      seed, "move near: the target brought to the object")
  x, y = _idx(task.object), _idx(task.target)
  gap = np.linalg.norm(view.object_pos[x, :2] - view.object_pos[y, :2])
  assert gap < 0.2                                          # the two did end up together
  assert np.linalg.norm(view.object_pos[x] - initial[x]) < 0.02   # X never moved
  assert FAILURE_MODES[outcome["mode"]] == "moved_target_instead"


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", ["place into bowl: the bowl held over the object",
                                  "place into bowl: the bowl put down on the object"])
def test_bowl_brought_to_the_object_is_named(seed, name):
  (_, task, _, _), (outcome, view, initial) = _case(seed, name)
  obj, bowl = _idx(task.object), _idx(task.target)
  planar = np.linalg.norm(view.object_pos[obj, :2] - view.object_pos[bowl, :2])
  inner = objects.object_arrays().bowl_inner_radius[bowl]
  assert planar < inner, (name, planar)                     # the bowl is over the object
  assert FAILURE_MODES[outcome["mode"]] == "moved_target_instead", (name, outcome)


@pytest.mark.parametrize("seed", SEEDS)
def test_can_held_tilted_in_the_air(seed):
  (_, task, _, _), (outcome, view, _) = _case(seed, "knock over: picked and held tilted")
  can = _idx(task.object)
  assert A.tilt_of(view.object_xmat[can]) > 60               # tilted like a knocked can
  assert view.object_pos[can, 2] > A.COUNTER_TOP_Z + 0.08     # ... but up in the hand
  assert not outcome["success"]


@pytest.mark.parametrize("seed", SEEDS)
def test_drawers_short_or_wrong(seed):
  _, (outcome, view, _) = _case(seed, "open drawer: the wrong drawer")
  assert view.drawer_opening[1] > 0.15 and FAILURE_MODES[outcome["mode"]] == "wrong_object"
  for name in ["open drawer: stopped short", "close drawer: stopped short"]:
    _, (outcome, _, _) = _case(seed, name)
    assert FAILURE_MODES[outcome["mode"]] == "terminated_early", (name, outcome)
