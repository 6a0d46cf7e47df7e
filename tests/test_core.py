"""evaluate_policy end to end with the tiny RT-1 (rendered smaller than the policy's images,
so they are resized), task balancing, suite resolution, the aggregation of records and
sharding (on a fake env whose outcomes show each episode's reset key; the same in the real
simulator is marked slow)."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotics_transformer import stats
from robotics_transformer.evaluation import agents, core, episode_video
from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy
from robotics_transformer.sim import suites as suites_lib
from robotics_transformer.sim.env import ClassroomEnv, EnvConfig
from robotics_transformer.evaluation.runner import episode_reset_keys
from robotics_transformer.sim.tasks import STEP_LIMITS, Skill, Task, unique_instructions

SPEC = {"mini": {"easy": [Task(Skill.PICK, "coke can"), Task(Skill.OPEN_DRAWER, "top")],
                 "hard": [Task(Skill.PICK, "coke can", distractors=(4, 4))]}}


@pytest.fixture(scope="module")
def env():
  tasks = [t for levels in SPEC.values() for ts in levels.values() for t in ts]
  emb = np.random.default_rng(0).normal(size=(len(unique_instructions(tasks)), 512))
  return ClassroomEnv(tasks, num_worlds=2, config=EnvConfig(height=32, width=40),
                      embeddings=emb.astype(np.float32))


def test_evaluate_tiny_policy(env, tiny_config, tiny_variables):
  policy = SequencePolicy(tiny_config, tiny_variables)
  results = core.evaluate_policy(policy, SPEC, episodes=3, rng=jax.random.key(1), env=env,
                                 videos=True, progress=False)
  # Every episode runs to its own task's limit (pick 35, open drawer 40), none is cut.
  assert results.agent == "rt1" and results.max_steps == 40
  assert len(results.episodes) == 6          # 3 per level, run as 3 batches of 2 worlds
  assert [e["level"] for e in results.episodes] == ["easy"] * 3 + ["hard"] * 3
  assert {e["skill"] for e in results.episodes[:3]} == {"pick", "open_drawer"}
  for e in results.episodes:
    limit = 35 if e["skill"] == "pick" else 40
    assert not e["truncated"] and e["mode"] in core.FAILURE_MODES
    assert 1 <= e["length"] <= limit
    assert e["length"] == limit or e["mode"] in ("success", "terminated_early", "wrong_object",
                                                 "not_held", "not_released",
                                                 "moved_target_instead")
  easy = results.suites["mini"]["levels"]["easy"]
  assert set(easy["skills"]) == {"pick", "open_drawer"}
  assert sum(easy["failure_modes"].values()) == 3
  assert set(results.videos) == {("mini", "pick"), ("mini", "open_drawer")}
  frames = results.videos[("mini", "pick")]
  first_pick = next(e for e in results.episodes if e["skill"] == "pick")
  # 32 x 40 renders enlarged 8x with a caption strip; the steps it saw plus the final state,
  # which is held (episode_video).
  assert frames.dtype == np.uint8
  assert frames.shape[1:] == (256 + episode_video.CAPTION_ROWS, 320, 3)
  assert frames.shape[0] == first_pick["length"] + episode_video.HOLD_FRAMES
  assert "terminated" in first_pick
  as_json = results.to_dict()
  assert as_json["suites"]["mini"]["rate"]["episodes"] == 6


def test_a_step_cap_below_a_task_limit_is_refused(env):
  with pytest.raises(ValueError, match=r"max_steps=2 is below .* 40 \(open_drawer"):
    core.evaluate_policy(agents.random_agent(), SPEC, episodes=3, rng=0, env=env,
                         max_steps=2, progress=False)


def test_balanced_tasks_cycles_skills():
  tasks = suites_lib.seen_tasks()
  chosen = core.balanced_tasks(tasks, 40, np.random.default_rng(0))
  counts = {s: sum(t.skill == s for t in chosen) for s in Skill}
  assert set(counts.values()) == {5}
  assert len(set(chosen)) > 8  # draws vary within a skill
  firsts = {tuple(t.skill for t in core.balanced_tasks(tasks, 3, np.random.default_rng(s)))
            for s in range(6)}
  assert len(firsts) > 1        # small runs cover different skills for different seeds


def test_resolve_suites():
  assert list(core.resolve_suites("all")) == list(suites_lib.SUITES)
  assert list(core.resolve_suites("distractors")["distractors"]) == ["easy", "medium", "hard"]
  with pytest.raises(ValueError, match="unknown suite"):
    core.resolve_suites("nope")
  # A skill label or instructions: one level of those tasks.
  drawers = core.resolve_suites("close_drawer")["close_drawer"]["all"]
  assert sorted(t.object for t in drawers) == ["bottom", "middle", "top"]
  two = core.resolve_suites("pick coke can;open the top drawer")
  assert [t.instruction for t in two["pick coke can;open the top drawer"]["all"]] == [
      "pick coke can", "open the top drawer"]


def test_summarize_against_hand_counts():
  def rec(level, skill, success, mode):
    return {"suite": "s", "level": level, "skill": skill, "success": success, "mode": mode}
  episodes = ([rec("a", "pick", True, "success")] * 3 + [rec("a", "pick", False, "timeout_progress")]
              + [rec("a", "open", False, "wrong_object")] * 2 + [rec("b", "pick", True, "success")])
  r = core.summarize("x", episodes, max_steps=10)
  level_a = r.suites["s"]["levels"]["a"]
  assert level_a["skills"]["pick"] == stats.binomial_rate(3, 4)
  assert level_a["rate"].rate == pytest.approx((0.75 + 0.0) / 2)
  assert level_a["failure_modes"]["wrong_object"] == 2
  assert level_a["failure_modes"]["success"] == 3
  suite = r.suites["s"]["rate"]
  assert suite.rate == pytest.approx((0.75 + 0.0 + 1.0) / 3) and suite.episodes == 7
  assert suite == stats.skill_weighted_rate({"a/pick": (3, 4), "a/open": (0, 2), "b/pick": (1, 1)})


def test_shards_split_world_batches_round_robin():
  # 7 episodes in batches of 2: batches 0..3 (the last holds episode 6 alone).
  assert core.shard_batches(7, 2, 0, 2) == [0, 2] and core.shard_batches(7, 2, 1, 2) == [1, 3]
  assert core.shard_episodes(7, 2, 0, 2) == [0, 1, 4, 5]
  assert core.shard_episodes(7, 2, 1, 2) == [2, 3, 6]
  assert core.shard_episodes(3, 2, 2, 3) == []  # more shards than batches
  with pytest.raises(ValueError, match=r"shard: expected 0 <= index < count, got \(2, 2\)"):
    core.shard_batches(7, 2, 2, 2)
  with pytest.raises(ValueError, match="shard 0 of 2 has 3 records, expected 4"):
    core.merge_shards("a", [[{}] * 3, [{}] * 3], 2, 10)


class _KeyedEnv:
  """A stand-in for ClassroomEnv (with a fake rollout and judge, see below): each world's
  outcome is derived from its reset key, so a record shows which key its episode got."""
  num_worlds = 2
  config = types.SimpleNamespace(height=32, width=40)

  def __init__(self, tasks):
    self.tasks = list(tasks)
    self.table = types.SimpleNamespace(
        step_limit=jnp.asarray([STEP_LIMITS[t.skill] for t in self.tasks]))

  def task_ids(self, tasks):
    return np.asarray([self.tasks.index(t) for t in tasks], np.int32)

  def reset(self, keys, task_ids):
    return types.SimpleNamespace(task_id=task_ids, key=jax.random.key_data(keys)[:, 0])


def _keyed_outcomes(env, initial, final):
  key = final.key
  return {"success": key % 2 == 0, "mode": jnp.where(key % 2 == 0, 0, 1 + key % 8),
          "truncated": key % 5 == 0, "terminated": key % 3 == 0,
          "task_displacement": (key % 1000).astype(jnp.float32) / 1000,
          "other_displacement": jnp.zeros(key.shape)}


def test_sharded_evaluation_records_are_the_whole_ones_and_keep_their_keys(monkeypatch):
  """evaluate_policy(shard=...) on a fake env (in seconds): each shard's records are the
  unsharded evaluation's records of its world batches, every episode judged with the reset key
  episode_reset_keys lists for it, and merge_shards joins them into the whole evaluation."""
  from robotics_transformer.evaluation import runner
  monkeypatch.setattr(runner.rollout_lib, "rollout", lambda env, act, agent_state, initial,
                      rng, num_steps, record_images: (initial, agent_state, {
                          "active": jnp.ones((num_steps, env.num_worlds), bool)}))
  monkeypatch.setattr(runner, "episode_outcomes", _keyed_outcomes)
  env = _KeyedEnv([t for levels in SPEC.values() for ts in levels.values() for t in ts])
  key = jax.random.key(2)
  kwargs = dict(episodes=5, rng=key, env=env, progress=False)   # 10 episodes: 5 batches
  whole = core.evaluate_policy(agents.random_agent(), SPEC, **kwargs)
  keys = episode_reset_keys(core.episode_key(key, "report"), 10, 2)[:, 0]
  assert [e["task_displacement"] for e in whole.episodes] == [
      round((int(k) % 1000) / 1000, 4) for k in keys]
  assert [e["success"] for e in whole.episodes] == [int(k) % 2 == 0 for k in keys]
  shards = [core.evaluate_policy(agents.random_agent(), SPEC, shard=(i, 3), **kwargs)
            for i in range(3)]
  # Batches 0, 3 / 1, 4 / 2: episodes 0-1, 6-7 / 2-3, 8-9 / 4-5.
  assert [len(s.episodes) for s in shards] == [4, 4, 2]
  assert shards[1].episodes == whole.episodes[2:4] + whole.episodes[8:10]
  merged = core.merge_shards(whole.agent, [s.episodes for s in shards], env.num_worlds,
                             whole.max_steps)
  assert merged.episodes == whole.episodes and merged.to_dict() == whole.to_dict()


@pytest.mark.slow
def test_sharded_evaluation_merges_to_the_whole_one(env):
  """The test above in the real simulator (slow: each batch costs ~40 s on a 2-core CPU):
  shard 1 of 2 gives the unsharded evaluation's records of its world batch, and merged with
  shard 0's records (taken from the whole run) they are the whole evaluation."""
  kwargs = dict(episodes=3, rng=jax.random.key(2), env=env, progress=False)
  whole = core.evaluate_policy(agents.random_agent(), SPEC, **kwargs)
  second = core.evaluate_policy(agents.random_agent(), SPEC, shard=(1, 2), **kwargs)
  # 6 episodes in batches of 2: shard 0 runs batches 0 and 2, shard 1 batch 1 (episodes 2, 3:
  # the easy level's last and the hard level's first).
  assert second.episodes == whole.episodes[2:4]
  assert [e["level"] for e in second.episodes] == ["easy", "hard"]
  first = [whole.episodes[i]
           for i in core.shard_episodes(len(whole.episodes), env.num_worlds, 0, 2)]
  merged = core.merge_shards(whole.agent, [first, second.episodes], env.num_worlds,
                             whole.max_steps)
  assert merged.episodes == whole.episodes
  assert merged.to_dict() == whole.to_dict()
