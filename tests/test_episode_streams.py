"""Model selection and final reporting never share episodes (issue 26, item 5), and the
classroom hold-out of unseen instructions (item 6)."""

import types

import jax
import ml_collections
import pytest

from robotics_transformer.data import config as data_config
from robotics_transformer.data import holdout
from robotics_transformer.evaluation import core
from robotics_transformer.evaluation.runner import episode_reset_keys
from robotics_transformer.sim import suites
from robotics_transformer.train_lib import sim_eval


def _episodes(purpose, seed, episodes, num_worlds, suite="seen"):
  """(instruction, reset key) of every episode an evaluation of ``purpose`` runs."""
  key = jax.random.key(seed)
  plan = core.plan_episodes(suite, episodes, key, purpose)
  keys = episode_reset_keys(core.episode_key(key, purpose), len(plan), num_worlds)
  return [(t.instruction, tuple(k)) for (_, _, t), k in zip(plan, keys.tolist())]


@pytest.mark.parametrize("num_worlds", [8, 16])
def test_selection_and_report_episodes_are_disjoint(num_worlds):
  # The case: sim_eval (seen, seed 0) against evaluate --seed=0.
  select = _episodes("selection", 0, 24, num_worlds)
  report = _episodes("report", 0, 24, num_worlds)
  assert not set(select) & set(report)
  assert not {k for _, k in select} & {k for _, k in report}
  # Each stream is reproducible (so the disjointness is not noise of an unseeded draw).
  assert select == _episodes("selection", 0, 24, num_worlds)
  # Across seeds too: no selection seed reuses a report episode of seeds 0-2.
  reports = {k for s in range(3) for _, k in _episodes("report", s, 24, num_worlds)}
  selections = {k for s in range(3) for _, k in _episodes("selection", s, 24, num_worlds)}
  assert not reports & selections


def test_unknown_purpose_is_refused():
  with pytest.raises(ValueError, match="purpose must be one of"):
    core.plan_episodes("seen", 2, jax.random.key(0), "tuning")


def _training_config(suite, held_out=()):
  config = ml_collections.ConfigDict()
  config.model = ml_collections.ConfigDict({"image_height": 32, "image_width": 40})
  config.data = data_config.get_config()
  config.data.held_out_instructions = tuple(held_out)
  config.sim_eval = ml_collections.ConfigDict({
      "suite": suite, "episodes": 6, "seed": 0, "num_worlds": 2, "max_steps": 0,
      "video": False, "encoder": "usem3", "embedding_cache": ""})
  return config


def test_sim_eval_runs_the_selection_stream(monkeypatch):
  made, calls = {}, []

  def fake_make_env(tasks, num_worlds, image_size, encoder, cache):
    made["tasks"] = list(tasks)
    return "env"

  def fake_evaluate(policy, suite, episodes, key, **kw):
    calls.append(dict(kw, key=key, episodes=episodes, suite=suite, agent=policy))
    return types.SimpleNamespace(suites={}, videos={})

  monkeypatch.setattr(core, "make_env", fake_make_env)
  monkeypatch.setattr(core, "evaluate_policy", fake_evaluate)
  from robotics_transformer.sequence_agent import sequence_policy
  monkeypatch.setattr(sequence_policy, "SequencePolicy",
                      lambda config, variables: types.SimpleNamespace(variables=variables))
  evaluate = sim_eval.make_sim_evaluator(_training_config("seen"), "/tmp/unused")
  evaluate({"step": 0}, 0)
  evaluate({"step": 5}, 5)
  assert calls[0]["purpose"] == "selection" and calls[0]["max_steps"] is None
  planned = core.plan_episodes("seen", 6, jax.random.key(0), "selection")
  assert made["tasks"] == [t for _, _, t in planned]
  # Each evaluation passes its own variables through the same agent functions, which is what
  # lets evaluate_policy reuse the compiled rollout (runner.EpisodeRunner).
  first, second = calls[0]["agent"], calls[1]["agent"]
  assert first.params == {"step": 0} and second.params == {"step": 5}
  assert first.act is second.act and first.init is second.init


def test_sim_eval_refuses_unseen_instructions_not_held_out(monkeypatch):
  monkeypatch.setattr(core, "make_env", lambda *a: "env")
  with pytest.raises(ValueError, match="not held out"):
    sim_eval.make_sim_evaluator(_training_config("unseen"), "/tmp/unused")
  held = data_config.with_classroom_holdout(_training_config("unseen").data)
  sim_eval.make_sim_evaluator(_training_config("unseen", held.held_out_instructions),
                              "/tmp/unused")


def test_classroom_holdout_covers_the_unseen_suite():
  config = data_config.get_config()
  config.held_out_instructions = ("Pick  Coke Can",)
  held = data_config.with_classroom_holdout(config).held_out_instructions
  assert held[0] == "pick coke can" and len(held) == 54
  assert config.held_out_instructions == ("Pick  Coke Can",)      # the input is not changed
  unseen = [t.instruction for level in suites.suite("unseen").values() for t in level]
  assert holdout.unseen_leaks(held, unseen) == []
  assert len(holdout.unseen_leaks((), unseen)) == len(set(unseen)) > 0
  seen = [t.instruction for level in suites.suite("seen").values() for t in level]
  assert holdout.unseen_leaks((), seen) == []                    # seen tasks are not unseen


def test_evaluate_warns_about_a_policy_trained_on_unseen_instructions():
  from robotics_transformer import evaluate
  plan = core.plan_episodes("unseen", 4, jax.random.key(0))
  leaky = types.SimpleNamespace(config=_training_config("seen"))
  assert evaluate.unseen_leaks_of(leaky, plan)
  held = data_config.with_classroom_holdout(data_config.get_config()).held_out_instructions
  clean = types.SimpleNamespace(config=_training_config("seen", held))
  assert evaluate.unseen_leaks_of(clean, plan) == []
  assert evaluate.unseen_leaks_of(None, plan) == []
