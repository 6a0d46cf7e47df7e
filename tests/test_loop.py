"""The training loop with the small FakeNetwork on a synthetic dataset: metrics files, the
sim-evaluation hook keeping the best checkpoint, resume giving the losses of an uninterrupted
run, and the reliability tests (SIGKILL during steps and during a checkpoint save; a corrupt
latest checkpoint), whose thorough variant is marked slow."""

import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from robotics_transformer.data import synthetic
from robotics_transformer.sequence_agent import checkpointing
from robotics_transformer.train_lib import loop
from robotics_transformer.train_lib.sim_eval import SimEvalResult
from fake_network import FakeNetwork
from train_worker import IMAGE_SHAPE, worker_config

WORKER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "train_worker.py")
STEPS = 8


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  return synthetic.write_synthetic_dataset(
      tmp_path_factory.mktemp("data"), "syn", num_episodes=8, steps_per_episode=(5, 9),
      image_shape=IMAGE_SHAPE)


def read_losses(workdir):
  """{step: loss}, the last logged value per step (a resumed run's lines come later)."""
  losses = {}
  path = os.path.join(workdir, "logs", "metrics.jsonl")
  if not os.path.exists(path):
    return losses
  with open(path) as f:
    for line in f:
      try:
        record = json.loads(line)
      except ValueError:  # a line cut by SIGKILL
        continue
      if "train/loss" in record:
        losses[record["step"]] = record["train/loss"]
  return losses


def logged_steps(workdir):
  steps = []
  with open(os.path.join(workdir, "logs", "metrics.jsonl")) as f:
    for line in f:
      try:
        steps.append(json.loads(line)["step"])
      except ValueError:  # a line cut by SIGKILL
        continue
  return steps


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory):
  """Losses of an uninterrupted in-process run of STEPS steps."""
  workdir = str(tmp_path_factory.mktemp("reference"))
  loop.train_and_evaluate(worker_config(dataset, STEPS), workdir, network=FakeNetwork(),
                          progress=False)
  return read_losses(workdir)


class FakeEvaluator:
  """Success 0.5 at step 4, 0.25 otherwise; records the calls."""

  def __init__(self):
    self.calls = []

  def __call__(self, variables, step):
    assert "params" in variables and "batch_stats" in variables
    self.calls.append(step)
    rate = 0.5 if step == 4 else 0.25
    return SimEvalResult(success={"pick": rate, "open_drawer": rate},
                         episodes={"pick": 2, "open_drawer": 2})


def test_run_writes_metrics_and_keeps_best(dataset, tmp_path, reference):
  config = worker_config(dataset, 6, checkpoint_every=100)
  config.sim_eval.enabled = True
  config.sim_eval.every_steps = 2
  config.train.max_to_keep = 1
  config.train.eval_every_steps = 3
  config.train.eval_num_batches = 1
  evaluator = FakeEvaluator()
  result = loop.train_and_evaluate(config, str(tmp_path), network=FakeNetwork(),
                                   evaluator=evaluator, progress=False)
  assert evaluator.calls == [2, 4, 6]
  assert result.step == 6 and result.best_step == 4
  assert result.sim_result.overall == 0.25
  steps = sorted(int(d) for d in os.listdir(result.checkpoint_dir))
  assert steps == [4, 6]  # the latest plus the best by sim success
  _, best = checkpointing.restore_policy_variables(str(tmp_path), step="best")
  _, latest = checkpointing.restore_policy_variables(str(tmp_path))
  assert not np.allclose(best["params"]["Dense_0"]["kernel"],
                         latest["params"]["Dense_0"]["kernel"])
  records = [json.loads(line) for line in open(os.path.join(result.log_dir, "metrics.jsonl"))]
  sim = [r for r in records if "sim/success" in r]
  assert [r["step"] for r in sim] == [2, 4, 6] and sim[1]["sim/success/pick"] == 0.5
  assert [r["step"] for r in records if "eval/accuracy" in r] == [3, 6]
  train = [r for r in records if "train/loss" in r]
  assert train[0]["train/windows_per_second"] > 0 and "train/accuracy/step_5" in train[0]
  assert any(name.startswith("events.out.tfevents") for name in os.listdir(result.log_dir))
  # Same data, rng and config as the reference run: identical losses.
  for step in range(1, 7):
    assert read_losses(str(tmp_path))[step] == pytest.approx(reference[step], rel=1e-6)


def test_resume_in_process_equals_uninterrupted(dataset, tmp_path, reference, capsys):
  workdir = str(tmp_path)
  loop.train_and_evaluate(worker_config(dataset, 3, checkpoint_every=3), workdir,
                          network=FakeNetwork(), progress=False)
  assert "resumed" not in capsys.readouterr().out
  loop.train_and_evaluate(worker_config(dataset, STEPS), workdir, network=FakeNetwork(),
                          progress=False)
  assert f"resumed from step 3 ({workdir}/checkpoints)" in capsys.readouterr().out
  losses = read_losses(workdir)
  assert sorted(losses) == list(range(1, STEPS + 1))
  for step in losses:
    assert losses[step] == pytest.approx(reference[step], rel=1e-6), step


def start_worker(workdir, dataset, steps=STEPS, every=2, devices=None):
  env = dict(os.environ, PYTHONPATH=os.path.dirname(WORKER))
  if devices:  # a data-parallel run over this many CPU devices
    env.update(XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
               JAX_PLATFORMS="cpu")
  return subprocess.Popen([sys.executable, WORKER, workdir, dataset, str(steps), str(every)],
                          env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def finish(proc, timeout=300):
  _, err = proc.communicate(timeout=timeout)
  assert proc.returncode == 0, err.decode()[-3000:]
  return err.decode()


def kill_when(proc, condition, timeout=300, poll=0.002):
  """SIGKILLs ``proc`` as soon as ``condition()`` holds; returns False if it ended first."""
  deadline = time.monotonic() + timeout
  while time.monotonic() < deadline:
    if condition():
      proc.send_signal(signal.SIGKILL)
      proc.wait()
      return True
    if proc.poll() is not None:
      return False
    time.sleep(poll)
  proc.kill()
  raise TimeoutError("worker did not reach the kill point")


def saving(workdir):
  folder = os.path.join(workdir, "checkpoints")
  return os.path.isdir(folder) and any("tmp" in d for d in os.listdir(folder))


def check_resumed_like_reference(workdir, reference, restarts):
  losses = read_losses(workdir)
  assert sorted(losses) == list(range(1, STEPS + 1))
  for step in losses:
    assert losses[step] == pytest.approx(reference[step], rel=1e-6), step
  steps = logged_steps(workdir)
  resumed_at = [b - 1 for a, b in zip(steps, steps[1:]) if b <= a]
  assert len(resumed_at) <= restarts
  # Every restart continued right after a complete checkpoint (every 2 steps).
  assert all(s % 2 == 0 for s in resumed_at), steps


def test_sigkill_during_step_then_during_save_then_resume(dataset, tmp_path, reference):
  workdir = str(tmp_path)
  kill_step = random.Random(0).randint(3, 5)
  proc = start_worker(workdir, dataset)
  assert kill_when(proc, lambda: max(read_losses(workdir) or [0]) >= kill_step)
  resumed = max(read_losses(workdir))
  proc = start_worker(workdir, dataset)
  # Killed while a checkpoint is being written (its temporary folder exists).
  assert kill_when(proc, lambda: saving(workdir) and max(read_losses(workdir)) > resumed)
  finish(start_worker(workdir, dataset))
  check_resumed_like_reference(workdir, reference, restarts=2)


def test_corrupt_latest_checkpoint_is_skipped(dataset, tmp_path, reference):
  workdir = str(tmp_path)
  loop.train_and_evaluate(worker_config(dataset, 6), workdir, network=FakeNetwork(),
                          progress=False)
  train_dir = os.path.join(workdir, "checkpoints", "6", "train")
  for name in os.listdir(train_dir):
    if name.startswith("ocdbt") or name == "d":
      path = os.path.join(train_dir, name)
      subprocess.run(["rm", "-rf", path], check=True)
  loop.train_and_evaluate(worker_config(dataset, STEPS), workdir, network=FakeNetwork(),
                          progress=False)
  assert os.listdir(os.path.join(workdir, "checkpoints_corrupt"))[0].startswith("6.")
  check_resumed_like_reference(workdir, reference, restarts=1)


def test_checkpoint_of_four_devices_resumes_on_one(dataset, tmp_path, reference):
  """A run data-parallel over 4 CPU devices, checkpointed at step 4, resumed by this 1-device
  process: every loss equals the 1-device uninterrupted run's (float tolerance: the 4-device
  step sums its gradients in another order)."""
  workdir = str(tmp_path)
  assert "devices 4" in finish(start_worker(workdir, dataset, steps=4, every=4, devices=4))
  assert sorted(read_losses(workdir)) == [1, 2, 3, 4]
  loop.train_and_evaluate(worker_config(dataset, STEPS), workdir, network=FakeNetwork(),
                          progress=False)
  assert logged_steps(workdir) == list(range(1, STEPS + 1))  # resumed at 5, not restarted
  losses = read_losses(workdir)
  for step in losses:
    assert losses[step] == pytest.approx(reference[step], rel=1e-4), step


@pytest.mark.slow
def test_repeated_random_sigkills(dataset, tmp_path, reference):
  """Five kills at random moments (steps, saves, start-up), then a clean finish."""
  workdir = str(tmp_path)
  rnd = random.Random(1)
  for _ in range(5):
    proc = start_worker(workdir, dataset)
    time.sleep(rnd.uniform(2.0, 12.0))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
  finish(start_worker(workdir, dataset))
  check_resumed_like_reference(workdir, reference, restarts=6)


def test_metric_writer_isolates_a_cut_line(tmp_path):
  from robotics_transformer.train_lib.metric_writers import MetricWriter
  writer = MetricWriter(str(tmp_path))
  writer.write_scalars(1, {"loss": 0.5}, "train")
  writer.close()
  with open(writer.jsonl_path, "a") as f:
    f.write('{"step": 2, "train/lo')  # what a SIGKILL mid-write leaves
  writer = MetricWriter(str(tmp_path))
  writer.write_scalars(2, {"loss": 0.25}, "train")
  writer.close()
  assert read_losses(str(tmp_path)) == {1: 0.5, 2: 0.25}


def test_skipped_steps_are_reported():
  # nonfinite_steps is the mean over the interval: 2 of 4 steps skipped -> 0.5.
  message = loop.skipped_steps_message({"loss": 1.0, "nonfinite_steps": 0.5}, 4, 8)
  assert message.startswith("2 of the 4 steps up to step 8 were skipped")
  assert loop.skipped_steps_message({"loss": 1.0, "nonfinite_steps": 0.0}, 4, 8) is None


@pytest.mark.parametrize("change", ["optimizer", "data"])
def test_refused_resume_leaves_the_workdir_as_it_was(dataset, tmp_path, change):
  workdir = str(tmp_path)
  loop.train_and_evaluate(worker_config(dataset, 2, checkpoint_every=2), workdir,
                          network=FakeNetwork(), progress=False)
  config_path = os.path.join(workdir, checkpointing.CONFIG_FILE)
  jsonl = os.path.join(workdir, "logs", "metrics.jsonl")
  before = open(config_path, "rb").read(), open(jsonl, "rb").read()
  config = worker_config(dataset, 4)
  if change == "optimizer":
    config.train.optimizer.learning_rate *= 2
    error, match = checkpointing.ConfigMismatchError, "train.optimizer.learning_rate"
  else:
    config.data.seed += 1
    error, match = ValueError, "different data config"
  with pytest.raises(error, match=match):
    loop.train_and_evaluate(config, workdir, network=FakeNetwork(), progress=False)
  assert (open(config_path, "rb").read(), open(jsonl, "rb").read()) == before
  saved, _ = checkpointing.restore_policy_variables(workdir)  # the run is still loadable
  assert saved.train.optimizer.learning_rate == worker_config(dataset, 2).train.optimizer.learning_rate


def test_invalid_episode_stops_the_run_before_anything_is_written(tmp_path):
  # Found by the validation pass before the first step, not when its segment comes up (a NaN
  # action used to stop a run after 8 steps, with 3 checkpoints written, and its resume again).
  rng = np.random.default_rng(0)
  episodes = [synthetic.synthetic_episode(rng, 6, IMAGE_SHAPE) for _ in range(8)]
  episodes[5]["action"]["world_vector"][3, 2] = np.nan
  bad = synthetic.write_unvalidated_dataset(tmp_path / "data", "bad", episodes, IMAGE_SHAPE)
  workdir = str(tmp_path / "run")
  with pytest.raises(ValueError, match=r"1 invalid episode\(s\) found before training:\n  "
                                       r"dataset 'bad' episode 5 .*world_vector"):
    loop.train_and_evaluate(worker_config(bad, STEPS), workdir, network=FakeNetwork(),
                            progress=False)
  assert not os.path.exists(os.path.join(workdir, checkpointing.CONFIG_FILE))
  assert not os.path.exists(os.path.join(workdir, "logs"))
  assert not os.listdir(os.path.join(workdir, "checkpoints")) if os.path.isdir(
      os.path.join(workdir, "checkpoints")) else True


@pytest.mark.parametrize("section,field,value", [
    ("train", "num_train_steps", -5),  # exited 0 after writing a workdir
    ("train", "log_every_steps", 0),  # ZeroDivisionError after the first step
    ("train", "checkpoint_every_steps", 0),
    ("data", "batch_size", -2),
])
def test_bad_config_is_refused_before_anything_runs(dataset, tmp_path, section, field, value):
  config = worker_config(dataset, 4)
  config[section][field] = value
  workdir = tmp_path / "run"
  with pytest.raises(ValueError, match=rf"config.{section}.{field}: expected an integer >= 1, "
                                       rf"got {value}"):
    loop.train_and_evaluate(config, str(workdir), network=FakeNetwork(), progress=False)
  assert not workdir.exists()


TRAIN_LIB = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                         "robotics_transformer", "train_lib")


def test_train_lib_never_imports_the_simulator_or_the_experiments():
  # Importing every train_lib module loads no simulator module (nor the demo-data preparation
  # above it, which collects demos in the simulator).
  code = ("import pkgutil, importlib, sys\n"
          "import robotics_transformer.train_lib as t\n"
          "import robotics_transformer.train_lib.loop\n"
          "for m in pkgutil.iter_modules(t.__path__):\n"
          "  importlib.import_module('robotics_transformer.train_lib.' + m.name)\n"
          "print(sorted(n for n in sys.modules if n.startswith(('robotics_transformer.sim', "
          "'robotics_transformer.experiments'))))\n")
  proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                        timeout=300)
  assert proc.returncode == 0, proc.stderr[-2000:]
  assert proc.stdout.strip().splitlines()[-1] == "[]"
  # Nor does any function of theirs import one later (imports inside functions included).
  import ast
  for name in sorted(os.listdir(TRAIN_LIB)):
    if not name.endswith(".py"):
      continue
    with open(os.path.join(TRAIN_LIB, name)) as f:
      tree = ast.parse(f.read())
    for node in ast.walk(tree):
      if isinstance(node, ast.ImportFrom) and node.module:
        targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
      elif isinstance(node, ast.Import):
        targets = [a.name for a in node.names]
      else:
        continue
      upward = [t for t in targets if t.startswith(("robotics_transformer.sim",
                                                     "robotics_transformer.experiments"))]
      assert not upward, f"train_lib/{name}:{node.lineno} imports {upward}"


def test_an_unprepared_demo_config_is_refused_before_anything_runs(dataset, tmp_path):
  config = worker_config(dataset, 2)
  config.demo_data.enabled = True   # asks for the demo set, which only the CLI prepares
  config.demo_data.cache_dir = str(tmp_path / "cache")
  workdir = tmp_path / "run"
  with pytest.raises(ValueError, match=r"config.demo_data.enabled: the training loop does not "
                                       r"make the demo set.*got syn="):
    loop.train_and_evaluate(config, str(workdir), network=FakeNetwork(), progress=False)
  assert not workdir.exists()
  inside = worker_config(dataset, 2)
  inside.demo_data.enabled = True
  inside.demo_data.cache_dir = os.path.dirname(os.path.dirname(dataset))  # dataset lies below
  loop.check_demo_data_prepared(inside)
  loop.check_demo_data_prepared(worker_config(dataset, 2))  # demo set off: nothing to check
