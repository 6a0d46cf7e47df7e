"""benchmarks/paper_table.py: row parsing, which rows are the same training run, the training
data each row gets, and reading finished rows back from paper_table.json."""

import types

import pytest

from benchmark_loading import benchmark_module
from robotics_transformer.evaluation import core as evaluation
from robotics_transformer.evaluation import report
from robotics_transformer.experiments import row_training

DATASET = "/data/demos/classroom_demos/1.0.0"


@pytest.fixture(scope="module")
def pt():
  with benchmark_module("paper_table") as module:
    yield module


def _args(**kw):
  return types.SimpleNamespace(**{"steps": 0, "batch_size": 0, "seed": 0,
                                  "pretrained_efficientnet": "", "out": "/tmp/x",
                                  "checkpoint_every": 0, **kw})


def _key(pt, row, **kw):
  config = pt.training_config(pt.parse_run(row), row_training.SCALES["cpu"], _args(**kw), DATASET)
  return pt.config_key(config)


def test_parse_run(pt):
  assert pt.parse_run("gato") == pt.Run("gato", model_row="gato")
  assert pt.parse_run("data:51") == pt.Run("data:51", data_percent=51)
  assert pt.parse_run("tasks:75") == pt.Run("tasks:75", task_percent=75)
  for bad in ("data:0", "data:101", "tasks:x", "resnet"):
    with pytest.raises(ValueError, match="unknown row"):
      pt.parse_run(bad)


def test_same_training_run_detection(pt):
  # No ImageNet weights: no_pretraining trains exactly what rt1 trains; data:100 is rt1.
  assert _key(pt, "no_pretraining") == _key(pt, "rt1") == _key(pt, "data:100")
  # With weights the two differ (rt1 starts from them, no_pretraining does not).
  assert _key(pt, "no_pretraining", pretrained_efficientnet="/w") != _key(
      pt, "rt1", pretrained_efficientnet="/w")
  keys = {_key(pt, r) for r in ("rt1", "bcz", "gato", "no_history", "data:51", "tasks:75")}
  assert len(keys) == 6
  # The checkpoint cadence changes when a run saves, not what it trains: a run resumed with
  # another --checkpoint_every is the same row.
  assert _key(pt, "rt1", checkpoint_every=100) == _key(pt, "rt1")
  assert _key(pt, "rt1", steps=50) != _key(pt, "rt1")
  # Recomputing transformer blocks changes memory, not the run.
  plain = pt.training_config(pt.parse_run("gato"), row_training.SCALES["gpu"], _args(), DATASET)
  assert plain.model.remat_layers  # on for the full-size Gato-like row
  flipped = plain.copy_and_resolve_references()
  flipped.model.remat_layers = False
  assert pt.config_key(flipped) == pt.config_key(plain)
  flipped.model.num_layers = 6
  assert pt.config_key(flipped) != pt.config_key(plain)


def test_row_training_data(pt):
  def config(row):
    return pt.training_config(pt.parse_run(row), row_training.SCALES["cpu"], _args(), DATASET)
  # data:P trains on the first P% of the 95% training share; every row evaluates train[95%:].
  assert config("rt1").data.datasets.demos.train_split == "train[:95%]"
  assert config("data:51").data.datasets.demos.train_split == f"train[:{round(0.95 * 51)}%]"
  assert {config(r).data.datasets.demos.eval_split for r in ("rt1", "data:22")} == {
      "train[95%:]"}
  # tasks:75 holds out the last quarter of the pick instructions (12 -> 9 kept).
  held = config("tasks:75").data.held_out_instructions
  assert len(held) == 3 and all(h.startswith("pick ") for h in held)
  assert config("rt1").data.held_out_instructions == ()


def _summary(agent, successes):
  episodes = [{"suite": "seen", "level": "all", "instruction": "pick apple", "skill": "pick",
               "success": s, "mode": "success" if s else "timeout_no_progress", "length": 5,
               "truncated": False, "task_displacement": 0.0, "other_displacement": 0.0}
              for s in successes]
  return evaluation.summarize(agent, episodes, 35)


def test_finished_rows_read_back(pt, tmp_path):
  results = _summary("rt1", (True, False, False, False))
  config = pt.training_config(pt.parse_run("rt1"), row_training.SCALES["cpu"], _args(), DATASET)
  path = str(tmp_path / "paper_table.json")
  reused = _summary("data:100", (True, False, False, False))
  report.write_json(path, [results, reused], metadata={
      "rt1": {"row": "rt1", "latency_ms": 3.0, "config": config.to_dict()},
      "data:100": {"row": "data:100", "same_as": "rt1", "latency_ms": 3.0,
                   "config": config.to_dict()}})
  rows = pt.finished_rows(path)
  assert list(rows) == [pt.config_key(config)]
  row = rows[pt.config_key(config)]
  assert row["row"] == "rt1" and "same_as" not in row   # the run itself, not its reuse
  assert row["latency_ms"] == 3.0
  assert row["results"].suites["seen"]["rate"].rate == pytest.approx(1 / 4)   # 1 of 4
  assert pt.finished_rows(str(tmp_path / "missing.json")) == {}


@pytest.mark.parametrize("num_demos", [5, 10, 11, 19, 20, 21, 48, 1024])
def test_held_out_episodes_round_to_the_closest_episode(pt, num_demos):
  # train[95%:] starts at 95% of the episodes rounded half up (integer arithmetic).
  start = (95 * num_demos + 50) // 100
  assert pt.held_out_episodes(num_demos) == num_demos - start


def test_too_few_demos_for_the_held_out_split_fail_before_any_work(pt, tmp_path, capsys):
  # 10 episodes: train[95%:] starts at round(9.5) = 10, so it is empty.
  with pytest.raises(SystemExit):
    pt.main(["--scale=cpu", "--demos=10", f"--out={tmp_path}"])
  assert "--demos=10" in capsys.readouterr().err
  assert not (tmp_path / "demos").exists()


def test_a_failed_row_is_reported_and_the_others_still_run(pt, tmp_path, monkeypatch, capsys):
  monkeypatch.setattr(pt.collect, "collect_demos", lambda *a, **k: types.SimpleNamespace(
      dataset_dir=DATASET, episodes_written=48))
  ran = []

  def fake_run_row(run, config, scale, args, plan):
    ran.append(run.name)
    if run.name == "gato":
      raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 133.93GiB"
                         "\nallocator details")
    return {"row": run.name, "results": _summary(run.name, (True, False)), "train_s": 1.0,
            "steps": 2, "final_loss": 0.5, "params": 10, "latency_ms": 1.0,
            "held_out": {"accuracy": 0.5}, "workdir": str(tmp_path / run.name),
            "network": "N", "config": config.to_dict()}

  monkeypatch.setattr(pt, "run_row", fake_run_row)
  # An earlier run's finished row that this run does not ask for.
  earlier = pt.training_config(pt.parse_run("no_history"), row_training.SCALES["cpu"],
                               _args(), DATASET)
  report.write_json(str(tmp_path / "paper_table.json"), [_summary("no_history", (True,))],
                    metadata={"no_history": {"row": "no_history", "latency_ms": 2.0,
                                             "config": earlier.to_dict()}})
  status = pt.main(["--scale=cpu", "--rows=bcz,gato,rt1", "--demos=48", f"--out={tmp_path}"])
  assert status == 1
  assert ran == ["bcz", "gato", "rt1"]  # rt1 still ran after gato failed
  table = (tmp_path / "paper_table.md").read_text()
  assert "| bcz |" in table and "| rt1 |" in table and "| gato |" not in table
  assert ("- gato: RuntimeError: RESOURCE_EXHAUSTED: Out of memory while trying to allocate "
          "133.93GiB\n") in table
  assert "row gato FAILED" in capsys.readouterr().err
  saved = pt.finished_rows(str(tmp_path / "paper_table.json"))
  assert sorted(r["row"] for r in saved.values()) == ["bcz", "no_history", "rt1"]
  # The rerun retries only gato: bcz, rt1 come from the JSON.
  ran.clear()
  pt.main(["--scale=cpu", "--rows=bcz,gato,rt1", "--demos=48", f"--out={tmp_path}"])
  assert ran == ["gato"]


def test_a_row_config_error_fails_before_the_collection(pt, tmp_path, capsys):
  # The small scale's recipe warms up for 200 steps, so 3 steps is an invalid schedule.
  with pytest.raises(SystemExit):
    pt.main(["--scale=small", "--rows=rt1", "--steps=3", "--demos=48", f"--out={tmp_path}"])
  err = capsys.readouterr().err
  assert "row rt1" in err and "config.train.num_train_steps" in err and "(200)" in err
  assert not (tmp_path / "demos").exists()


def test_small_scale_trains_the_gpu_recipe(pt):
  # The small scale is configs/training.py:small's model and optimiser on the scale's demos.
  from robotics_transformer.configs import training
  recipe = training.get_config("small")
  config = pt.training_config(pt.parse_run("rt1"), row_training.SCALES["small"], _args(),
                              DATASET)
  assert config.model.to_dict() == recipe.model.to_dict()
  assert config.train.optimizer.to_dict() == recipe.train.optimizer.to_dict()
  assert (config.data.batch_size, config.train.num_train_steps) == (128, 3000)
  assert (config.data.image_height, config.data.image_width) == (128, 160)
  assert not config.demo_data.enabled and config.sim_eval.every_steps == 0
