"""Train RT-1: ``python -m robotics_transformer.train [--config=...] [--workdir=...]``.

With no flags: the ``tiny`` model on the embedded demo set (16 scripted "close the drawer"
demos, generated and cached on first use); then a simulated evaluation of the same skill from
new initial states, a success table and where the logs, checkpoints and videos are. The
README states the measured time and result on a 2-core CPU.

Examples::

    python -m robotics_transformer.train
    python -m robotics_transformer.train --config=robotics_transformer/configs/training.py:rt1 \\
        --config.data.data_dir=/data/tfds --config.model.dtype=bfloat16 --workdir=runs/rt1
    python -m robotics_transformer.train --config.train.num_train_steps=50  # any field
    python -m robotics_transformer.train --data=/tmp/demos --workdir=runs/own_data  # your RLDS
    python -m robotics_transformer.train --data=/data/a/1.0.0@2 --data=name:0.1.0@1  # a mixture

Re-running with the same ``--workdir`` resumes from its newest readable checkpoint. Multi-host:
set JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID on every host (see
docs/training_loop.md); every host runs the same command. ``--num_local_processes=N`` runs N
such processes on this machine.
"""

from __future__ import annotations

import math
import os
import sys

import jax
from absl import app
from absl import flags
from ml_collections import config_flags

from robotics_transformer import cli
from robotics_transformer.experiments import demo_data
from robotics_transformer.train_lib import config_checks
from robotics_transformer.train_lib import curves
from robotics_transformer.train_lib import data_flag
from robotics_transformer.train_lib import launch
from robotics_transformer.train_lib import metric_writers
from robotics_transformer.train_lib import sharding
from robotics_transformer.train_lib.loop import TrainResult, enable_compilation_cache
from robotics_transformer.train_lib.loop import train_and_evaluate
from robotics_transformer.train_lib.sim_eval import format_table, make_sim_evaluator

_DEFAULT_CONFIG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "configs",
                               "training.py") + ":tiny"

try:  # overrides are applied here: an unknown --config.<field> fails at import
  _CONFIG = config_flags.DEFINE_config_file(
      "config", _DEFAULT_CONFIG,
      "Training config file, 'path.py:model' (model: rt1, rt1_multirobot, tiny). Override "
      "fields with --config.<field>=<value>.", lock_config=True)
except (KeyError, AttributeError) as e:
  raise SystemExit(config_checks.unknown_override_message(e)) from None
_WORKDIR = flags.DEFINE_string(
    "workdir", "runs/tiny_demo", "Run folder (relative to the current directory; runs/ is in "
    ".gitignore): config.json, checkpoints/, logs/, videos/. An existing one is resumed.")
_DATA = flags.DEFINE_multi_string(
    "data", [], "Train on this RLDS dataset instead of the config's: DATASET[@WEIGHT], "
    "DATASET a dataset folder, a sim.collect --out folder or name:version under "
    "--config.data.data_dir; repeat for a mixture (train_lib/data_flag.py).")
VIDEO_DIR = "videos"
LEARNING_CURVE = "learning_curves.png"  # sim success and token accuracy vs step

_NO_PROGRESS = flags.DEFINE_bool("no_progress", False, "Hide the progress bar.")
_NUM_LOCAL_PROCESSES = flags.DEFINE_integer(
    "num_local_processes", 1, "Run as this many coordinated JAX processes on this machine "
    "(coordinator on 127.0.0.1, gloo CPU collectives; train_lib/launch.py). 1: one process.")
_LOCAL_DEVICES_PER_PROCESS = flags.DEFINE_integer(
    "local_devices_per_process", 1, "CPU devices of each process with --num_local_processes.")


def report(result: TrainResult, sim_enabled: bool = False) -> str:
  """The end-of-run summary printed by the CLI (``sim_enabled``: config.sim_eval.enabled)."""
  m = result.train_metrics
  paths = [f"logs (TensorBoard + metrics.jsonl): {result.log_dir}",
           f"checkpoints: {result.checkpoint_dir}"
           + (f" (best step by sim success: {result.best_step})"
              if result.best_step is not None else "")]
  if not m:  # a resumed run that had already reached num_train_steps: nothing ran
    return "\n".join([f"already trained: {result.step} steps (nothing to run; raise "
                      "--config.train.num_train_steps to train further, or score it with "
                      "`python -m robotics_transformer.evaluate`)"] + paths)
  lines = [f"trained {result.step} steps: loss {m.get('loss', math.nan):.4g}, token accuracy "
           f"{m.get('accuracy', math.nan):.3f}, {m.get('windows_per_second', math.nan):.3g} "
           "windows/s"]
  if result.eval_metrics:
    ce = result.eval_metrics.get("cross_entropy", math.nan)
    lines.append(f"eval split: token accuracy {result.eval_metrics['accuracy']:.3f}, "
                 f"cross-entropy {ce:.3f}")
  if result.sim_result is not None:
    lines += ["simulated evaluation:", format_table(result.sim_result)]
    if result.sim_result.video_path:
      lines.append(f"rollout video: {result.sim_result.video_path}")
    if result.sim_result.overall < 0.5:
      lines.append("to get further: more demos and steps, e.g. --config.demo_data.num_episodes="
                   "64 --config.train.num_train_steps=4000 (docs/training.md)")
  elif sim_enabled:
    lines.append("simulated evaluation: not run")
  else:
    lines.append("simulated evaluation: off (--config.sim_eval.enabled=False)")
  return "\n".join(lines + paths)


def main(argv: list[str]) -> None:
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  if _NUM_LOCAL_PROCESSES.value > 1:
    sys.exit(launch.run_cli_locally(
        "robotics_transformer.train", sys.argv[1:],
        ("num_local_processes", "local_devices_per_process"), _NUM_LOCAL_PROCESSES.value,
        _LOCAL_DEVICES_PER_PROCESS.value))
  sharding.initialize_distributed()
  config = _CONFIG.value
  if _DATA.value:
    try:
      config = data_flag.with_data(config, _DATA.value)
    except ValueError as e:
      raise app.UsageError(str(e)) from None
  try:  # before the simulated evaluation is built
    config_checks.check_config(config)
  except config_checks.ConfigError as e:
    raise SystemExit(f"train: {e}") from None  # the message alone (no usage text)
  workdir = os.path.abspath(_WORKDIR.value)
  evaluator = (make_sim_evaluator(config, os.path.join(workdir, VIDEO_DIR))
               if config.sim_eval.enabled else None)
  if config.demo_data.enabled:  # the loop only reads datasets: the demo set is made here
    enable_compilation_cache(config.train.compilation_cache_dir)  # its collection compiles
    config = demo_data.with_demo_dataset(config)
  result = train_and_evaluate(config, workdir, evaluator=evaluator,
                              progress=not _NO_PROGRESS.value)
  if jax.process_index() == 0:
    print(report(result, config.sim_eval.enabled), flush=True)
    curve = curves.plot_learning_curves(
        curves.read_metrics(os.path.join(result.log_dir, metric_writers.JSONL_FILE)),
        os.path.join(workdir, LEARNING_CURVE), episodes=config.sim_eval.episodes,
        title=f"{config.name}: {config.sim_eval.suite}")
    if curve:
      print(f"learning curves: {curve}", flush=True)


if __name__ == "__main__":
  cli.run(main)
