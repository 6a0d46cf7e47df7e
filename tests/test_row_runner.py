"""experiments.row_runner: a row reused from this run or the cache (only for the same key),
the rows of a table run in order with reuse, failures isolated and the JSON kept, the
evaluation settings of the key, the training wall time kept across loading calls, the
parameter count, the failed-row line and the config check before any work."""

import dataclasses
import json

import numpy as np
import pytest

from episode_records import episode_records, summary
from robotics_transformer.evaluation import core as evaluation_core
from robotics_transformer.experiments import heterogeneous_data as hd
from robotics_transformer.experiments import paper_table as pt
from robotics_transformer.experiments import results_cache, row_runner, row_training, tables
from robotics_transformer.train_lib import config_checks

DIRS = {"a": "/demos/a", "b": "/demos/b"}
DATASET = "/data/demos/classroom_demos/1.0.0"


def _hetero_evaluation(**changes):
  return dataclasses.replace(
      row_runner.Evaluation(hd.eval_plan(), 8, 0, 8, (64, 80)), **changes)


def _no_held_out(policy, config):
  raise AssertionError("held-out metrics should have come with the row")


def test_evaluation_is_reused_only_for_the_same_plan(tmp_path):
  spec = hd.row_spec(hd.MODELS[0], str(tmp_path), row_training.SCALES["cpu"], DIRS)
  evaluation = _hetero_evaluation()
  saved = evaluation_core.summarize(
      "a_only", episode_records("domain_a", [i < 2 for i in range(8)]), 35)
  path = str(tmp_path / "heterogeneous_data.json")
  results_cache.write_rows(path, [{"row": "a_only", "results": saved, "held_out": {},
                                   "config": spec.config.to_dict(),
                                   "evaluation": evaluation.settings()}])
  finished = results_cache.finished_rows(path, keyed_on_evaluation=True)

  def no_run():
    raise AssertionError("the cached evaluation should have been used")

  def key(ev):
    return results_cache.config_key(spec.config, ev.settings())

  got = row_runner.reuse_or_run(spec, key(evaluation), {}, finished, no_run,
                                _no_held_out)["results"]
  assert got.suites["domain_a"]["rate"].successes == 2 and got.max_steps == 35
  with pytest.raises(AssertionError, match="cached evaluation"):   # other seed
    row_runner.reuse_or_run(spec, key(_hetero_evaluation(seed=1)), {}, finished, no_run,
                            _no_held_out)


def test_evaluation_settings_change_with_what_the_results_depend_on():
  base = _hetero_evaluation().settings()
  assert json.loads(json.dumps(base)) == base   # JSON-able, stored with the row
  assert _hetero_evaluation().settings() == base  # the same plan: the same digest
  plan_a = {"domain_a": hd.eval_plan()["domain_a"]}
  for changed in (dict(seed=1), dict(episodes=9), dict(max_steps=80), dict(num_worlds=16),
                  dict(image_size=(128, 160)), dict(plan=plan_a)):
    assert _hetero_evaluation(**changed).settings() != base, changed


def _fake_row(spec, evaluation, ran, tmp_path):
  ran.append(spec.name)
  if spec.name == "gato":
    raise RuntimeError("RESOURCE_EXHAUSTED: out of memory\nallocator details")
  return {"row": spec.name, "results": summary(spec.name, (True, False)), "train_s": 1.0,
          "steps": 2, "final_loss": 0.5, "params": 10, "latency_ms": 1.0,
          "held_out": {"accuracy": 0.5}, "workdir": str(tmp_path / spec.name),
          "network": "N", "config": spec.config.to_dict(),
          "evaluation": evaluation.settings()}


def _specs(tmp_path, names, **training):
  return [pt.row_spec(pt.parse_run(n), str(tmp_path), row_training.SCALES["cpu"], DATASET,
                      **training) for n in names]


def test_run_rows_reuses_equal_runs_and_the_cache_and_isolates_failures(tmp_path, monkeypatch):
  ran = []
  monkeypatch.setattr(row_runner, "run_row",
                      lambda spec, evaluation, **kw: _fake_row(spec, evaluation, ran, tmp_path))
  evaluation = row_runner.Evaluation(pt.eval_suites("pick"), 2, 0, 8, (64, 80))
  writer = tables.TableWriter(str(tmp_path), "t", "#### t", pt.markdown)
  done, failed = row_runner.run_rows(_specs(tmp_path, ["rt1", "data:100", "gato", "bcz"]),
                                     evaluation, writer, held_out=_no_held_out)
  assert ran == ["rt1", "gato", "bcz"]           # data:100 trains what rt1 trains
  assert [r["row"] for r in done] == ["rt1", "data:100", "bcz"]
  assert done[1]["same_as"] == "rt1" and done[1]["results"].agent == "data:100"
  assert failed == {"gato": "RuntimeError: RESOURCE_EXHAUSTED: out of memory"}
  saved = json.loads((tmp_path / "t.json").read_text())
  assert [r["agent"] for r in saved["results"]] == ["rt1", "data:100", "bcz"]
  # Rerun of bcz alone: nothing runs, and the rows it did not ask for stay in the JSON.
  ran.clear()
  done, failed = row_runner.run_rows(_specs(tmp_path, ["bcz"]), evaluation, writer,
                                     held_out=_no_held_out)
  assert ran == [] and not failed and [r["row"] for r in done] == ["bcz"]
  saved = json.loads((tmp_path / "t.json").read_text())
  assert [r["agent"] for r in saved["results"]] == ["bcz", "rt1"]   # data:100 was a reuse
  # Keyed on the evaluation, other evaluation settings run the row again.
  row_runner.run_rows(_specs(tmp_path, ["bcz"]), dataclasses.replace(evaluation, seed=5),
                      writer, held_out=_no_held_out, keyed_on_evaluation=True)
  assert ran == ["bcz"]


def test_a_row_without_held_out_metrics_gets_them_from_its_checkpoint(tmp_path, monkeypatch):
  loaded = []
  monkeypatch.setattr(row_runner, "load_policy", lambda workdir: loaded.append(workdir) or "P")
  spec = _specs(tmp_path / "out", ["data:100"])[0]
  old = {"row": "rt1", "results": summary("rt1", (True,)), "config": spec.config.to_dict()}
  def held_out(policy, config):
    return {"policy": policy, "steps": config.train.num_train_steps}

  got = row_runner.reuse_row(spec, old, held_out)
  assert got["held_out"] == {"policy": "P", "steps": 100}
  assert loaded == [str(tmp_path / "out" / "rt1")]   # the run's folder, not data_100's
  assert got["row"] == "data:100" and got["results"].agent == "data:100"


def test_training_wall_time_is_the_training_calls(tmp_path):
  def trained(steps, train_s):
    return row_training.TrainedModel(policy=None, train_s=train_s, steps=steps,
                                     final_loss=None, config=None)
  assert row_runner.training_wall_s(str(tmp_path), trained(5, 100.0)) == 100.0
  assert row_runner.training_wall_s(str(tmp_path), trained(5, 2.0)) == 100.0  # only loaded
  assert row_runner.training_wall_s(str(tmp_path), trained(7, 50.0)) == 50.0  # trained on


def test_trainable_parameters_count_params_only():
  variables = {"params": {"a": np.zeros((3, 4)), "b": {"c": np.zeros(5)}},
               "batch_stats": {"mean": np.zeros(100)}}
  assert row_runner.trainable_parameters(variables) == 3 * 4 + 5


def test_error_line():
  assert row_runner.error_line(RuntimeError("RESOURCE_EXHAUSTED: x\n  details")) == (
      "RuntimeError: RESOURCE_EXHAUSTED: x")
  assert row_runner.error_line(config_checks.ConfigError(
      "2 invalid config value(s):\n  config.a: bad\n  config.b: bad")) == (
          "ConfigError: 2 invalid config value(s): config.a: bad config.b: bad")
  assert row_runner.error_line(ValueError()) == "ValueError"
  assert row_runner.error_line(ValueError("x" * 400)) == "ValueError: " + "x" * 300


def test_row_configs_are_checked_with_the_row_named():
  good, bad = _specs("/out", ["rt1", "bcz"])
  bad.config.train.num_train_steps = -5
  row_runner.check_row_configs([good])
  with pytest.raises(config_checks.ConfigError,
                     match=r"row bcz: 1 invalid (?s:.)*num_train_steps: expected an integer >= 1, "
                           r"got -5"):
    row_runner.check_row_configs([good, bad])


def test_training_time_over_resumed_calls_is_summed_from_the_log(tmp_path):
  # Call 1 logs steps 100-300 (checkpoint at 200) and is killed while writing a line; call 2
  # resumes from step 200 and logs 300 again (its first interval includes its compile) and 400.
  logs = tmp_path / "logs"
  logs.mkdir()
  records = [(100, 2.0), (200, 4.0), (300, 1.0), (400, 5.0)]
  with open(logs / "metrics.jsonl", "w") as f:
    for step, rate in [(100, 2.0), (200, 4.0), (300, 9.0)]:   # call 1 (its 300 is replaced)
      f.write(json.dumps({"step": step, "train/steps_per_second": rate}) + "\n")
    f.write('{"step": 30')                                    # the line the kill cut
    f.write("\n")
    for step, rate in records[2:]:                            # call 2
      f.write(json.dumps({"step": step, "train/steps_per_second": rate}) + "\n")
  expected = 100 / 2.0 + 100 / 4.0 + 100 / 1.0 + 100 / 5.0
  trained = row_training.TrainedModel(policy=None, train_s=7.0, steps=400, final_loss=None,
                                      config=None)
  assert row_runner.training_wall_s(str(tmp_path), trained) == pytest.approx(expected)
  # A log that does not reach the trained step falls back to the call's own time.
  short = row_training.TrainedModel(policy=None, train_s=7.0, steps=500, final_loss=None,
                                    config=None)
  assert row_runner.logged_training_s(str(tmp_path), 500) is None
  assert row_runner.training_wall_s(str(tmp_path), short) == 7.0


def test_rows_another_process_finishes_meanwhile_stay_in_the_json(tmp_path, monkeypatch):
  evaluation = row_runner.Evaluation(pt.eval_suites("pick"), 2, 0, 8, (64, 80))
  writer = tables.TableWriter(str(tmp_path), "t", "#### t", pt.markdown)
  other = tables.TableWriter(str(tmp_path), "t", "#### t", pt.markdown)
  ran = []

  def run_row(spec, evaluation, **kw):
    row = _fake_row(spec, evaluation, ran, tmp_path)
    if spec.name == "rt1":  # the other process finishes bcz while this one trains rt1
      other.write([_fake_row(_specs(tmp_path, ["bcz"])[0], evaluation, [], tmp_path)], {})
    return row

  monkeypatch.setattr(row_runner, "run_row", run_row)
  row_runner.run_rows(_specs(tmp_path, ["rt1", "no_history"]), evaluation, writer,
                      held_out=_no_held_out)
  saved = json.loads((tmp_path / "t.json").read_text())
  assert sorted(r["agent"] for r in saved["results"]) == ["bcz", "no_history", "rt1"]
