"""Running the rows of a comparison: train -> load -> evaluate -> time (:func:`run_row`), with
the finished rows of earlier runs reused from the table's results cache and one row's failure
isolated from the others (:func:`run_rows`).

A row is a training config trained in its own workdir (``row_training.train_model``: a run
there is resumed, a finished one only loaded), its policy checked to run its own network
(``evaluation.comparison.check_policy_runs_network``), scored in the simulator
(:class:`Evaluation`), on held-out demos (the caller's ``held_out`` function) and timed (the
training call's wall time, the evaluation's and, if asked, the policy step's latency).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import ml_collections
import numpy as np

from robotics_transformer.evaluation import comparison
from robotics_transformer.evaluation import core as evaluation_core
from robotics_transformer.experiments import results_cache, row_training, tables
from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy, load_policy
from robotics_transformer.train_lib import config_checks, curves, metric_writers

# (policy, its training config) -> JSON-able held-out metrics (e.g. token accuracy).
HeldOutFn = Callable[[SequencePolicy, ml_collections.ConfigDict], dict]
TRAIN_WALL_FILE = "train_wall.json"   # in a row's workdir: the training call's wall time


@dataclasses.dataclass
class Evaluation:
  """How every row of a comparison is scored in the simulator (``evaluate_policy``).

  Attributes:
    plan: suite -> level -> tasks (a ``SuiteSpec``).
    episodes: episodes per suite level.
    seed: the evaluation seed (task draws, scenes, agent noise).
    num_worlds: worlds simulated in parallel.
    image_size: render size (H, W).
    max_steps: cap on control steps per episode (None: each task's limit).
    share_env: build one env for all rows (one compilation; instruction embeddings cached
      at ``embedding_cache``) instead of one per row.
    embedding_cache: the shared env's embedding cache file (None: not cached).
  """
  plan: Mapping[str, Mapping[str, Sequence[Any]]]
  episodes: int
  seed: int
  num_worlds: int
  image_size: tuple[int, int]
  max_steps: int | None = None
  share_env: bool = False
  embedding_cache: str | None = None
  _env: Any = dataclasses.field(default=None, init=False, repr=False, compare=False)

  def settings(self) -> dict[str, Any]:
    """What the results depend on, for a row's cache key: episodes, seed, step cap, worlds,
    image size and a digest of the plan's tasks (their ``repr``, suite and level)."""
    tasks = {suite: {level: [repr(t) for t in tasks] for level, tasks in levels.items()}
             for suite, levels in self.plan.items()}
    digest = hashlib.sha256(json.dumps(tasks, sort_keys=True).encode()).hexdigest()[:16]
    return {"episodes": self.episodes, "seed": self.seed, "max_steps": self.max_steps,
            "num_worlds": self.num_worlds, "image_size": list(self.image_size),
            "plan_sha256": digest}

  def evaluate(self, policy: SequencePolicy, name: str, progress: bool = False
               ) -> evaluation_core.EvaluationResults:
    """``evaluate_policy`` of ``policy`` on the plan, reported under ``name``."""
    env = None
    if self.share_env:
      if self._env is None:
        tasks = [t for levels in self.plan.values() for tasks in levels.values() for t in tasks]
        self._env = evaluation_core.make_env(tasks, self.num_worlds, self.image_size,
                                             embedding_cache=self.embedding_cache)
      env = self._env
    results = evaluation_core.evaluate_policy(
        policy, self.plan, episodes=self.episodes, rng=self.seed, num_worlds=self.num_worlds,
        image_size=self.image_size, max_steps=self.max_steps, env=env, progress=progress)
    results.agent = name
    return results


@dataclasses.dataclass(frozen=True)
class RowSpec:
  """A row to run: its name, training config, run folder and the JSON-able fields its table
  shows beside the measurements (e.g. its training-data cell)."""
  name: str
  config: ml_collections.ConfigDict
  workdir: str
  fields: Mapping[str, Any] = dataclasses.field(default_factory=dict)


def row_workdir(out: str, name: str) -> str:
  """A row's run folder under ``out`` (``data:51`` -> ``<out>/data_51``)."""
  return os.path.join(out, name.replace(":", "_"))


def trainable_parameters(variables: Mapping[str, Any]) -> int:
  """Entries of ``variables["params"]`` (``summary.count_parameters``' ``trainable``)."""
  return sum(int(leaf.size) for leaf in jax.tree_util.tree_leaves(variables["params"]))


def logged_training_s(workdir: str, steps: int) -> float | None:
  """Seconds the training took to reach ``steps``, summed from its log
  (``<workdir>/logs/metrics.jsonl``: each interval's steps / ``train/steps_per_second``, the
  last record of a step repeated after a resume), so a run trained over several calls (some
  killed at a time limit) counts each of its steps once; None without a log reaching
  ``steps``."""
  path = os.path.join(workdir, "logs", metric_writers.JSONL_FILE)
  if not os.path.exists(path):
    return None
  logged, rates = curves.series(curves.read_metrics(path), "train/steps_per_second")
  if not len(logged) or logged[-1] != steps:
    return None
  return float(np.sum(np.diff(logged, prepend=0) / rates))


def training_wall_s(workdir: str, trained: row_training.TrainedModel) -> float:
  """The run's training time: :func:`logged_training_s` where the training log has it, else
  the wall time of the call that trained the run to ``trained.steps``, kept in
  ``<workdir>/train_wall.json`` (a later call that only loaded the finished run reports it,
  not its own seconds)."""
  logged = logged_training_s(workdir, trained.steps)
  if logged is not None:
    return logged
  path = os.path.join(workdir, TRAIN_WALL_FILE)
  if os.path.exists(path):
    with open(path) as f:
      saved = json.load(f)
    if saved.get("steps") == trained.steps:
      return float(saved["train_s"])
  with open(path, "w") as f:
    json.dump({"steps": trained.steps, "train_s": trained.train_s}, f)
  return trained.train_s


def run_row(spec: RowSpec, evaluation: Evaluation, *, held_out: HeldOutFn,
            latency_iters: int = 0, progress: bool = False) -> dict[str, Any]:
  """Trains ``spec`` (or resumes / loads its run), checks, evaluates and times its policy.

  Returns:
    The row: ``row`` (name), ``results`` (``EvaluationResults``), ``train_s``, ``eval_s``
    (simulated + held-out evaluation), ``steps``, ``final_loss``, ``params`` (trainable),
    ``held_out``, ``workdir``, ``network`` (class name), ``config`` (dict), ``evaluation``
    (:meth:`Evaluation.settings`), ``device`` (``tables.device_name``: where it was trained,
    evaluated and timed), ``latency_ms`` (p50 ms of a batch-1 policy step, when
    ``latency_iters`` > 0) and ``spec.fields``.
  """
  trained = row_training.train_model(spec.config, spec.workdir, progress=progress)
  train_s = training_wall_s(spec.workdir, trained)
  print(f"row {spec.name}: trained to step {trained.steps} in {trained.train_s:.0f} s "
        f"(final loss {trained.final_loss})", flush=True)  # logged before evaluation can fail
  policy = trained.policy
  comparison.check_policy_runs_network(policy)
  start = time.perf_counter()
  results = evaluation.evaluate(policy, spec.name, progress)
  metrics = held_out(policy, spec.config)
  row = {"row": spec.name, "results": results, "train_s": train_s,
         "eval_s": time.perf_counter() - start, "steps": trained.steps,
         "final_loss": None if trained.final_loss is None else float(trained.final_loss),
         "params": trainable_parameters(policy.variables), "held_out": metrics,
         "workdir": spec.workdir, "network": type(policy.network).__name__,
         "config": spec.config.to_dict(), "evaluation": evaluation.settings(),
         "device": tables.device_name(), **spec.fields}
  if latency_iters:
    row["latency_ms"] = comparison.latency_ms(policy, latency_iters)
  return row


def reuse_row(spec: RowSpec, row: Mapping[str, Any], held_out: HeldOutFn,
              same_as: str | None = None) -> dict[str, Any]:
  """``row`` (a finished run with ``spec``'s key) under ``spec``'s name and fields, marked
  ``same_as`` when it is another row of this table; held-out metrics computed from its
  checkpoint if it has none (rows of old tables)."""
  workdir = row.get("workdir") or row_workdir(os.path.dirname(spec.workdir), row["row"])
  reused = dict(row, **spec.fields, row=spec.name, workdir=workdir)
  reused["results"] = dataclasses.replace(row["results"], agent=spec.name)
  if same_as:
    reused["same_as"] = same_as
  if "held_out" not in reused:
    reused["held_out"] = held_out(load_policy(workdir), ml_collections.ConfigDict(row["config"]))
  return reused


def reuse_or_run(spec: RowSpec, key: str, this_run: Mapping[str, Mapping[str, Any]],
                 finished: Mapping[str, Mapping[str, Any]], run: Callable[[], dict],
                 held_out: HeldOutFn) -> dict[str, Any]:
  """The row of ``spec`` (cache key ``key``): an earlier row of this run with that key (then
  ``same_as`` it), else a finished row of the cache, else ``run()``."""
  if key in this_run:  # e.g. data:100 is the rt1 row; no_pretraining without weights
    return reuse_row(spec, this_run[key], held_out, same_as=this_run[key]["row"])
  if key in finished:
    return reuse_row(spec, finished[key], held_out)
  return run()


def check_row_configs(specs: Sequence[RowSpec]) -> None:
  """Raises ``config_checks.ConfigError`` ("row <name>: <its problems>") for the first row
  whose training config is invalid (run before any collection or training)."""
  for spec in specs:
    try:
      config_checks.check_config(spec.config)
    except config_checks.ConfigError as e:
      raise config_checks.ConfigError(f"row {spec.name}: {e}") from None


def error_line(error: Exception) -> str:
  """A failed row's one-line reason: the error's type and first line, or all its lines where
  the first only introduces a list (a ``ConfigError``'s), cut to 300 characters."""
  lines = [line.strip() for line in str(error).strip().splitlines()]
  message = " ".join(lines) if lines and lines[0].endswith(":") else lines[0] if lines else ""
  return type(error).__name__ + (f": {message[:300]}" if message else "")


def run_rows(specs: Sequence[RowSpec], evaluation: Evaluation, writer: tables.TableWriter, *,
             held_out: HeldOutFn, keyed_on_evaluation: bool = False, latency_iters: int = 0,
             progress: bool = False) -> tuple[list[dict], dict[str, str]]:
  """Runs (or reuses) every row in order, rewriting the table after each.

  Args:
    specs: the rows, in table order.
    evaluation: how each row is scored.
    writer: the table's outputs; its JSON is the results cache read first.
    held_out: a row's held-out metrics.
    keyed_on_evaluation: a cached row is reused only with the same evaluation settings
      (False: with the same training config, whatever it was evaluated on).
    latency_iters: timed batch-1 policy steps per row (0: not timed).
    progress: progress bars.

  Returns:
    (the rows, row name -> error of the rows that failed). A failed row (e.g. out of device
    memory) is reported and left out of the JSON; the rows after it still run. The JSON keeps
    the runs it holds when each row is written (read under ``results_cache.locked``), so
    processes running other rows into the same table at the same time lose none of them (a
    ``same_as`` row is an alias, not kept: it comes back when a run asks for it).
  """
  finished = results_cache.finished_rows(writer.json_path, keyed_on_evaluation)
  settings = evaluation.settings() if keyed_on_evaluation else None
  done: list[dict] = []
  by_key: dict[str, dict] = {}
  failed: dict[str, str] = {}  # row -> error: reported, not saved, retried by the next run
  for spec in specs:
    key = results_cache.config_key(spec.config, settings)
    try:
      done.append(reuse_or_run(
          spec, key, by_key, finished, held_out=held_out,
          run=lambda spec=spec: run_row(spec, evaluation, held_out=held_out,
                                        latency_iters=latency_iters, progress=progress)))
      by_key.setdefault(key, done[-1])
    except Exception as e:  # pylint: disable=broad-except
      # One row's failure (e.g. out of memory) must not cost the rows after it.
      traceback.print_exc()
      failed[spec.name] = error_line(e)
      print(f"row {spec.name} FAILED ({failed[spec.name]}); going on with the next row",
            file=sys.stderr, flush=True)
    names = {r["row"] for r in done}
    # Read again, not the snapshot of the start: rows another process finished into this
    # table meanwhile are kept, not overwritten.
    with results_cache.locked(writer.json_path):
      on_disk = results_cache.finished_rows(writer.json_path, keyed_on_evaluation)
      earlier = [r for k, r in on_disk.items() if k not in by_key and r["row"] not in names]
      print(writer.write(done, failed, earlier), flush=True)
  return done, failed
