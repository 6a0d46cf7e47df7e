"""experiments/paper_table.py and its script benchmarks/paper_table.py: row parsing, which rows
are the same training run, the training data each row gets, the held-out split, and the
script's runs (too few demos, a failed row, an earlier run's paper_table.json reused)."""

import json
import types

import pytest

from benchmark_loading import benchmark_module
from episode_records import summary
from robotics_transformer.evaluation import report
from robotics_transformer.experiments import paper_table as pt
from robotics_transformer.experiments import results_cache, row_runner, row_training
from robotics_transformer.sim import collect

DATASET = "/data/demos/classroom_demos/1.0.0"


@pytest.fixture(scope="module")
def script():
  with benchmark_module("paper_table") as module:
    yield module


def _key(row, **kw):
  config = pt.training_config(pt.parse_run(row), row_training.SCALES["cpu"], DATASET, **kw)
  return results_cache.config_key(config)


def test_parse_run():
  assert pt.parse_run("gato") == pt.Run("gato", model_row="gato")
  assert pt.parse_run("data:51") == pt.Run("data:51", data_percent=51)
  assert pt.parse_run("tasks:75") == pt.Run("tasks:75", task_percent=75)
  for bad in ("data:0", "data:101", "tasks:x", "resnet"):
    with pytest.raises(ValueError, match="unknown row"):
      pt.parse_run(bad)


def test_same_training_run_detection():
  # No ImageNet weights: no_pretraining trains exactly what rt1 trains; data:100 is rt1.
  assert _key("no_pretraining") == _key("rt1") == _key("data:100")
  # With weights the two differ (rt1 starts from them, no_pretraining does not).
  assert _key("no_pretraining", pretrained_efficientnet="/w") != _key(
      "rt1", pretrained_efficientnet="/w")
  keys = {_key(r) for r in ("rt1", "bcz", "gato", "no_history", "data:51", "tasks:75")}
  assert len(keys) == 6
  # The checkpoint cadence changes when a run saves, not what it trains: a run resumed with
  # another --checkpoint_every is the same row.
  assert _key("rt1", checkpoint_every=100) == _key("rt1")
  assert _key("rt1", steps=50) != _key("rt1")
  # Recomputing transformer blocks changes memory, not the run.
  plain = pt.training_config(pt.parse_run("gato"), row_training.SCALES["gpu"], DATASET)
  assert plain.model.remat_layers  # on for the full-size Gato-like row
  flipped = plain.copy_and_resolve_references()
  flipped.model.remat_layers = False
  assert results_cache.config_key(flipped) == results_cache.config_key(plain)
  flipped.model.num_layers = 6
  assert results_cache.config_key(flipped) != results_cache.config_key(plain)


def test_row_training_data():
  def config(row):
    return pt.training_config(pt.parse_run(row), row_training.SCALES["cpu"], DATASET)
  # data:P trains on the first P% of the 95% training share; every row evaluates train[95%:].
  assert config("rt1").data.datasets.demos.train_split == "train[:95%]"
  assert config("data:51").data.datasets.demos.train_split == f"train[:{round(0.95 * 51)}%]"
  assert {config(r).data.datasets.demos.eval_split for r in ("rt1", "data:22")} == {
      "train[95%:]"}
  # tasks:75 holds out the last quarter of the pick instructions (12 -> 9 kept).
  held = config("tasks:75").data.held_out_instructions
  assert len(held) == 3 and all(h.startswith("pick ") for h in held)
  assert config("rt1").data.held_out_instructions == ()


@pytest.mark.parametrize("num_demos", [5, 10, 11, 19, 20, 21, 48, 1024])
def test_held_out_episodes_round_to_the_closest_episode(num_demos):
  # train[95%:] starts at 95% of the episodes rounded half up (integer arithmetic).
  start = (95 * num_demos + 50) // 100
  assert pt.held_out_episodes(num_demos) == num_demos - start


def test_too_few_demos_for_the_held_out_split_fail_before_any_work(script, tmp_path, capsys):
  # 10 episodes: train[95%:] starts at round(9.5) = 10, so it is empty.
  with pytest.raises(SystemExit):
    script.main(["--scale=cpu", "--demos=10", f"--out={tmp_path}"])
  assert "--demos=10" in capsys.readouterr().err
  assert not (tmp_path / "demos").exists()


def _fake_collection(monkeypatch):
  monkeypatch.setattr(collect, "collect_demos", lambda *a, **k: types.SimpleNamespace(
      dataset_dir=DATASET, episodes_written=48))


def test_a_failed_row_is_reported_and_the_others_still_run(script, tmp_path, monkeypatch,
                                                            capsys):
  _fake_collection(monkeypatch)
  ran = []

  def fake_run_row(spec, evaluation, **kwargs):
    ran.append(spec.name)
    if spec.name == "gato":
      raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 133.93GiB"
                         "\nallocator details")
    return {"row": spec.name, "results": summary(spec.name, (True, False)), "train_s": 1.0,
            "steps": 2, "final_loss": 0.5, "params": 10, "latency_ms": 1.0,
            "held_out": {"accuracy": 0.5}, "workdir": str(tmp_path / spec.name),
            "network": "N", "config": spec.config.to_dict()}

  monkeypatch.setattr(row_runner, "run_row", fake_run_row)
  # An earlier run's finished row that this run does not ask for.
  earlier = pt.training_config(pt.parse_run("no_history"), row_training.SCALES["cpu"], DATASET)
  report.write_json(str(tmp_path / "paper_table.json"), [summary("no_history", (True,))],
                    metadata={"no_history": {"row": "no_history", "latency_ms": 2.0,
                                             "config": earlier.to_dict()}})
  status = script.main(["--scale=cpu", "--rows=bcz,gato,rt1", "--demos=48",
                        f"--out={tmp_path}"])
  assert status == 1
  assert ran == ["bcz", "gato", "rt1"]  # rt1 still ran after gato failed
  table = (tmp_path / "paper_table.md").read_text()
  assert "| bcz |" in table and "| rt1 |" in table and "| gato |" not in table
  assert ("- gato: RuntimeError: RESOURCE_EXHAUSTED: Out of memory while trying to allocate "
          "133.93GiB\n") in table
  assert "row gato FAILED" in capsys.readouterr().err
  saved = results_cache.finished_rows(str(tmp_path / "paper_table.json"))
  assert sorted(r["row"] for r in saved.values()) == ["bcz", "no_history", "rt1"]
  # The rerun retries only gato: bcz, rt1 come from the JSON.
  ran.clear()
  script.main(["--scale=cpu", "--rows=bcz,gato,rt1", "--demos=48", f"--out={tmp_path}"])
  assert ran == ["gato"]


def test_a_row_config_error_fails_before_the_collection(script, tmp_path, capsys):
  # The small scale's recipe warms up for 200 steps, so 3 steps is an invalid schedule.
  with pytest.raises(SystemExit):
    script.main(["--scale=small", "--rows=rt1", "--steps=3", "--demos=48",
                 f"--out={tmp_path}"])
  err = capsys.readouterr().err
  assert "row rt1" in err and "config.train.num_train_steps" in err and "(200)" in err
  assert not (tmp_path / "demos").exists()


def test_small_scale_trains_the_gpu_recipe():
  # The small scale is configs/training.py:small's model and optimiser on the scale's demos.
  from robotics_transformer.configs import training
  recipe = training.get_config("small")
  config = pt.training_config(pt.parse_run("rt1"), row_training.SCALES["small"], DATASET)
  assert config.model.to_dict() == recipe.model.to_dict()
  assert config.train.optimizer.to_dict() == recipe.train.optimizer.to_dict()
  assert (config.data.batch_size, config.train.num_train_steps) == (128, 3000)
  assert (config.data.image_height, config.data.image_width) == (128, 160)
  assert not config.demo_data.enabled and config.sim_eval.every_steps == 0


def test_an_earlier_runs_paper_table_json_is_reused(script, tmp_path, monkeypatch):
  """A paper_table.json as the script wrote it before the experiments layer (its rows'
  metadata without evaluation settings or eval_s; a reused row marked same_as) is read back:
  its rows are not run again, whatever --episodes says, and stay in the rewritten JSON."""
  _fake_collection(monkeypatch)

  def no_run(spec, evaluation, **kwargs):
    raise AssertionError(f"row {spec.name} should have come from paper_table.json")

  monkeypatch.setattr(row_runner, "run_row", no_run)
  config = pt.training_config(pt.parse_run("rt1"), row_training.SCALES["cpu"], DATASET)
  old = {"train_s": 812.0, "steps": 100, "final_loss": 0.0123, "params": 1234567,
         "latency_ms": 41.5, "held_out": {"accuracy": 0.625, "cross_entropy": 1.5},
         "workdir": str(tmp_path / "rt1"), "network": "TransformerNetwork",
         "config": config.to_dict()}
  report.write_json(str(tmp_path / "paper_table.json"),
                    [summary("rt1", (True, True, False, False)),
                     summary("data:100", (True, True, False, False))],
                    metadata={"rt1": {"row": "rt1", **old},
                              "data:100": {"row": "data:100", "same_as": "rt1", **old}})
  status = script.main(["--scale=cpu", "--rows=rt1,data:100", "--demos=48", "--episodes=7",
                        f"--out={tmp_path}"])
  assert status == 0
  lines = (tmp_path / "paper_table.md").read_text().splitlines()
  rt1 = next(line for line in lines if line.startswith("| rt1 |"))
  # 2 of 4 seen episodes; 62.5% / 1.50 held out; the old row's latency, params, steps, wall.
  assert rt1.startswith("| rt1 | 50 [") and "] (n=4) | 62.5% / 1.50 |" in rt1
  assert "| 62.5% / 1.50 | 41.5 | 1,234,567 | 100 | 812 | 97 / 76 / 83 / 59 / 15 |" in rt1
  assert any(line.startswith("| data:100 (= rt1) | 50 [") for line in lines)
  with open(tmp_path / "paper_table.json") as f:
    saved = json.load(f)
  assert saved["metadata"]["rt1"]["train_s"] == 812.0
  assert saved["metadata"]["data:100"]["same_as"] == "rt1"
  assert [r["agent"] for r in saved["results"]] == ["rt1", "data:100"]


def _rate(successes, episodes):
  from robotics_transformer import stats  # pylint: disable=g-import-not-at-top
  return stats.binomial_rate(successes, episodes)


@pytest.mark.parametrize("ours_a, ours_b, paper, want", [
    ((40, 64), (5, 64), (97, 72), "holds"),                    # [50, 73] vs [3, 17]: disjoint
    ((8, 64), (5, 64), (97, 72), "holds, intervals overlap"),
    ((5, 64), (8, 64), (97, 72), "reversed, intervals overlap"),
    ((2, 64), (40, 64), (97, 72), "reversed"),
    ((3, 64), (3, 64), (97, 72), "tie, intervals overlap"),
    ((40, 64), (5, 64), (59, 59), "paper ties"),
])
def test_ordering_verdict(ours_a, ours_b, paper, want):
  assert pt.ordering_verdict(_rate(*ours_a), _rate(*ours_b), *paper) == want


def test_orderings_compare_rt1_with_each_row_per_suite():
  def row(name, seen, unseen, same_as=None):
    suites = {"seen": {"rate": _rate(*seen)}, "unseen": {"rate": _rate(*unseen)}}
    return {"row": name, "results": types.SimpleNamespace(suites=suites), "same_as": same_as}
  rows = [row("rt1", (40, 64), (0, 64)), row("bcz", (5, 64), (0, 64)),
          row("data:100", (40, 64), (0, 64), same_as="rt1"), row("gato", (45, 64), (1, 64))]
  lines = pt.orderings_markdown(rows).splitlines()
  assert len(lines) == 2 + 4  # header, rule, (bcz, gato) x (seen, unseen); no same_as row
  assert lines[2] == ("| bcz | Seen Tasks | 97 vs 72 | 62 [50, 73] (n=64) vs 8 [3, 17] (n=64) "
                      "| holds |")
  assert lines[3].endswith("| 76 vs 19 | 0 [0, 6] (n=64) vs 0 [0, 6] (n=64) "
                           "| tie, intervals overlap |")
  assert lines[4].endswith("| reversed, intervals overlap |")  # gato seen 45/64 > rt1's 40/64
  assert pt.orderings_markdown(rows[1:]) == ""  # no rt1 row: nothing to order


def test_fed_back_table_lists_the_rows_that_measured_it():
  rows = [{"row": "rt1", "held_out": {"accuracy": 0.78, "last_frame/accuracy": 0.8,
                                      "fed_back/accuracy": 0.8}},
          {"row": "bcz", "held_out": {"accuracy": 0.2}},      # measured before it existed
          {"row": "gato", "held_out": {"accuracy": 0.84, "last_frame/accuracy": 0.845,
                                       "fed_back/accuracy": 0.3}},
          {"row": "data:100", "same_as": "rt1", "held_out": {"last_frame/accuracy": 0.8,
                                                             "fed_back/accuracy": 0.8}}]
  assert pt.fed_back_markdown(rows).splitlines()[2:] == [
      "| rt1 | 80.0% | 80.0% | +0.0 |", "| gato | 84.5% | 30.0% | -54.5 |"]
  assert pt.fed_back_markdown(rows[1:2]) == ""


def test_table_only_rewrites_the_table_from_the_json_and_runs_nothing(script, tmp_path,
                                                                      monkeypatch, capsys):
  def fail(*args, **kwargs):
    raise AssertionError("--table_only must not collect, train or evaluate")

  monkeypatch.setattr(collect, "collect_demos", fail)
  monkeypatch.setattr(row_runner, "run_row", fail)
  # The rows trained elsewhere (the device's /tmp/ptg): the JSON was brought back here.
  demos = "/tmp/ptg/demos/classroom_demos/1.0.0"
  meta = {}
  for row in ("rt1", "bcz"):
    config = pt.training_config(pt.parse_run(row), row_training.SCALES["cpu"], demos)
    meta[row] = {"row": row, "train_s": 9.0, "steps": 100, "final_loss": 0.1, "params": 7,
                 "latency_ms": 2.0, "held_out": {"accuracy": 0.5}, "network": "N",
                 "workdir": str(tmp_path / row), "config": config.to_dict(),
                 "device": "NVIDIA H100 80GB HBM3 x 1" if row == "rt1" else "NVIDIA H200 x 1"}
  report.write_json(str(tmp_path / "paper_table.json"),
                    [summary("rt1", (True, True, False, False)),
                     summary("bcz", (False, False, False, True))], metadata=meta)
  assert script.main(["--scale=cpu", "--rows=rt1,bcz", "--table_only", f"--out={tmp_path}"]) == 0
  table = (tmp_path / "paper_table.md").read_text()
  assert "| rt1 | 50 [" in table and "| bcz | 25 [" in table
  assert "rt1: NVIDIA H100 80GB HBM3 x 1; bcz: NVIDIA H200 x 1" in table   # two devices
  assert "| bcz | Seen Tasks | 97 vs 72 | 50 [" in table                   # the orderings
  with pytest.raises(SystemExit):
    script.main(["--scale=cpu", "--rows=rt1,gato", "--table_only", f"--out={tmp_path}"])
  assert "rows ['gato'] are not finished" in capsys.readouterr().err


def test_trained_demos_dir_is_the_rows_one_folder():
  def row(folder):
    return {"config": {"data": {"datasets": {pt.DEMOS_LABEL: {"dataset": folder}}}}}
  assert pt.trained_demos_dir({}) is None
  assert pt.trained_demos_dir({"a": row("/x/1.0.0"), "b": row("/x/1.0.0")}) == "/x/1.0.0"
  with pytest.raises(ValueError, match="different demo folders"):
    pt.trained_demos_dir({"a": row("/x/1.0.0"), "b": row("/y/1.0.0")})
