"""The training loop behind ``python -m robotics_transformer.train`` (the role of the original's
TF-Agents ``Learner`` driving ``SequenceAgent.train``).

``train_and_evaluate(config, workdir)`` trains on the datasets ``config.data`` names; it never
makes one (the ``train`` CLI prepares the embedded demo set first, ``experiments.demo_data``):

0. the config checked (``config_checks``: every bad value named at once), then every
   episode of the splits it will read checked once (``data.validate_episodes``;
   ``pipeline.validate_data``): an invalid one stops the run here, before anything is built
   or written (``data.invalid_episodes="skip"``: logged, then dropped when read);
1. device mesh over all devices (``("data",)``), state replicated, batches sharded;
2. resume from the newest readable checkpoint in ``workdir`` (train state, rng and the input
   pipeline's position), else initialise (optionally from ImageNet EfficientNet weights);
3. steps of the jitted ``SequenceAgent.train_step`` with a progress bar; metrics every
   ``log_every_steps`` to TensorBoard + JSONL (``train/...``, with windows/s);
4. offline evaluation on the data's eval split every ``eval_every_steps`` (``eval/...``);
5. simulated evaluation every ``sim_eval.every_steps`` and at the end (``sim/...``), saved as
   the checkpoint's ``sim_success`` so the best step is kept;
6. an async checkpoint every ``checkpoint_every_steps``, at every simulated evaluation and at
   the end.

Step ``s`` (0-based) trains on the pipeline's batch ``s`` with rng ``fold_in(rng, s)``, so a run
killed and resumed from a checkpoint at step ``c`` computes the same losses for steps ``>= c``
as an uninterrupted run. A resumed run appends to the JSONL: steps between the last
checkpoint and the kill appear twice (the later line is the resumed run's).
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import ml_collections
from absl import logging
from tqdm import tqdm

from robotics_transformer import models
from robotics_transformer.data import pipeline
from robotics_transformer.sequence_agent import checkpointing
from robotics_transformer.sequence_agent import compile_options
from robotics_transformer.sequence_agent import sequence_agent as agent_lib
from robotics_transformer.sequence_agent import train_state as train_state_lib
from robotics_transformer.train_lib import config_checks
from robotics_transformer.train_lib import metric_writers
from robotics_transformer.train_lib import sharding
from robotics_transformer.train_lib.sim_eval import SimEvalResult, SimEvaluator, result_scalars


@dataclasses.dataclass
class TrainResult:
  """What a finished run reports (paths are absolute)."""
  step: int
  train_metrics: dict[str, float]
  eval_metrics: dict[str, float] | None
  sim_result: SimEvalResult | None
  workdir: str
  log_dir: str
  checkpoint_dir: str
  best_step: int | None


def enable_compilation_cache(path: str) -> None:
  """JAX's persistent compilation cache in ``path`` (``train.compilation_cache_dir``; "":
  off), for programs that take at least a second to compile."""
  if path:
    jax.config.update("jax_compilation_cache_dir", os.path.expanduser(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def _initial_variables(network: nn.Module, config: ml_collections.ConfigDict,
                       rng: jax.Array) -> dict[str, Any]:
  variables = models.init_variables(network, config.model, rng)
  return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


def _load_pretrained(state: train_state_lib.TrainState, weights_dir: str
                     ) -> train_state_lib.TrainState:
  from robotics_transformer.film_efficientnet import pretrained_efficientnet_encoder  # pylint: disable=g-import-not-at-top
  variables = pretrained_efficientnet_encoder.load_pretrained_efficientnet(
      jax.device_get(state.variables), weights_dir, path=train_state_lib.EFFICIENTNET_PATH)
  return state.replace(params=variables["params"], batch_stats=variables["batch_stats"])


def evaluate_offline(eval_step, state, config: ml_collections.ConfigDict,
                     mesh) -> dict[str, float]:
  """Summed metrics of ``eval_step(state, batch)`` over the eval split, summarised
  (``sequence_agent.summarize``).

  Args:
    eval_step: ``(state, batch) -> metrics`` (``{name: (total, count)}``), e.g. the jitted
      ``SequenceAgent.eval_step`` or ``sequence_agent.eval_step`` with the network bound.
    state: its first argument (a train state, or variables), passed through unchanged.
    config: a training config: ``config.data`` names the eval split,
      ``config.train.eval_num_batches`` caps the batches (None: one full pass).
    mesh: the device mesh the batches are sharded over (``sharding.make_mesh``).

  Raises:
    ValueError: the eval split produced no batch.
  """
  data = ml_collections.ConfigDict(config.data.to_dict())
  data.eval_num_batches = config.train.eval_num_batches
  total = None
  with pipeline.make_eval_iterator(data, mesh=mesh, batch_axis=sharding.BATCH_AXIS) as it:
    for batch in it:
      total = agent_lib.add_metrics(total, eval_step(state, batch))
  if total is None:
    raise ValueError("the eval split produced no batch (data.datasets.*.eval_split)")
  return agent_lib.summarize(total)


def check_demo_data_prepared(config: ml_collections.ConfigDict) -> None:
  """Raises ValueError when ``config.demo_data.enabled`` but ``config.data.datasets`` is not the
  prepared demo set: the loop trains on the datasets its config names and never makes one;
  ``experiments.demo_data.with_demo_dataset(config)`` (run by the ``train`` CLI) puts the demo
  set, a folder under ``demo_data.cache_dir``, there first."""
  if not config.demo_data.enabled:
    return
  cache = os.path.abspath(os.path.expanduser(config.demo_data.cache_dir))
  outside = [f"{label}={dataset.dataset!r}" for label, dataset in config.data.datasets.items()
             if not os.path.abspath(os.path.expanduser(str(dataset.dataset))).startswith(
                 cache + os.sep)]
  if outside or not config.data.datasets:
    raise ValueError(
        "config.demo_data.enabled: the training loop does not make the demo set; expected "
        f"config.data.datasets to be the prepared one, under demo_data.cache_dir={cache!r} "
        "(experiments.demo_data.with_demo_dataset(config) prepares it, as the train CLI "
        "does), got " + (", ".join(outside) or "no dataset")
        + "; or set config.demo_data.enabled=False to train on config.data.datasets")


def skipped_steps_message(train_metrics: Mapping[str, float], interval_steps: int,
                          done: int) -> str | None:
  """The warning for a logging interval with skipped steps (``nonfinite_steps`` is the fraction
  of the interval's ``interval_steps`` steps that ``SequenceAgent.train_step`` skipped), or
  None when none was skipped."""
  skipped = round(train_metrics.get("nonfinite_steps", 0.0) * interval_steps)
  if not skipped:
    return None
  return (f"{skipped} of the {interval_steps} steps up to step {done} were skipped (a NaN/Inf "
          "input value, loss or BatchNorm statistic; the state was left unchanged): "
          "train/nonfinite_steps")


def train_and_evaluate(config: ml_collections.ConfigDict, workdir: str, *,
                       network: nn.Module | None = None,
                       evaluator: SimEvaluator | None = None,
                       progress: bool = True) -> TrainResult:
  """Trains (or resumes) the run in ``workdir``; see the module docstring.

  Args:
    config: a training config (``robotics_transformer.configs.training``).
    workdir: checkpoints, logs and ``config.json`` go here.
    network: overrides ``models.build_network(config.model)`` (tests).
    evaluator: the simulated evaluation (None: skipped).
    progress: show a tqdm progress bar.
  """
  config_checks.check_config(config)  # every field, before anything runs
  train_cfg = config.train
  workdir = os.path.abspath(workdir)
  check_demo_data_prepared(config)
  enable_compilation_cache(train_cfg.compilation_cache_dir)
  mesh = sharding.make_mesh()
  sharding.check_batch_size(config.data.batch_size, mesh, train_cfg.accumulation_steps)
  if config.data.get("validate_episodes", True):  # before anything is built or written
    pipeline.validate_data(config.data, ("train", "eval") if train_cfg.eval_every_steps
                           else ("train",), process_index=jax.process_index(),
                           process_count=jax.process_count())
  replicated, batch_sharded = sharding.replicated(mesh), sharding.batch_sharded(mesh)

  network = network or models.build_network(config.model)
  init_rng, train_rng = jax.random.split(jax.random.PRNGKey(train_cfg.seed))
  abstract_variables = jax.eval_shape(
      lambda rng: _initial_variables(network, config, rng), init_rng)
  tx, schedule = train_state_lib.make_optimizer(train_cfg.optimizer, train_cfg.num_train_steps,
                                                abstract_variables["params"])
  agent = agent_lib.SequenceAgent(network, tx, schedule,
                                  accumulation_steps=train_cfg.accumulation_steps,
                                  freeze_efficientnet=train_cfg.optimizer.freeze_efficientnet,
                                  loss_normalization=train_cfg.loss_normalization)

  def init_state(rng):
    return agent.init_state(_initial_variables(network, config, rng), train_rng)

  abstract_state = sharding.abstract_with_sharding(jax.eval_shape(init_state, init_rng),
                                                   replicated)
  checkpointer = checkpointing.TrainCheckpointer(
      workdir, config, max_to_keep=train_cfg.max_to_keep, keep_best=train_cfg.keep_best,
      async_save=train_cfg.async_checkpointing)
  restored = checkpointer.restore_latest(abstract_state)
  if restored is not None:
    state, data_state = restored
    if jax.process_index() == 0:  # said at any log level: the run continues an earlier one
      print(f"resumed from step {int(state.step)} ({checkpointer.directory})", flush=True)
  else:
    data_state = None
    state = jax.jit(init_state, out_shardings=replicated)(init_rng)
    if train_cfg.pretrained_efficientnet:
      state = jax.device_put(_load_pretrained(state, train_cfg.pretrained_efficientnet),
                             replicated)

  train_step = jax.jit(agent.train_step, in_shardings=(replicated, batch_sharded),
                       out_shardings=(replicated, replicated),
                       compiler_options=compile_options.train_step_compiler_options())
  eval_step = jax.jit(agent.eval_step, in_shardings=(replicated, batch_sharded),
                      out_shardings=replicated)
  start = int(jax.device_get(state.step))
  num_steps = train_cfg.num_train_steps
  batch_size = config.data.batch_size
  train_metrics: dict[str, float] = {}
  eval_metrics = None
  sim_result = None
  sim_every = config.sim_eval.every_steps if evaluator is not None else 0
  try:
    train_iter = pipeline.make_train_iterator(config.data, mesh=mesh,
                                              batch_axis=sharding.BATCH_AXIS, state=data_state)
  except BaseException:  # e.g. a pipeline state of another data config
    checkpointer.close()
    raise
  # Only now, with the checkpoint's model/optimiser and data configs accepted, is anything of
  # this run written: a refused resume leaves the workdir (and its config.json) as it was.
  checkpointing.write_config(workdir, config)
  writer = metric_writers.MetricWriter(workdir)
  bar = tqdm(total=num_steps, initial=start, desc="train", unit="step", dynamic_ncols=True,
             disable=not progress or jax.process_index() != 0)
  try:
    pending, interval_start, interval_steps = None, time.perf_counter(), 0
    for step in range(start, num_steps):
      state, metrics = train_step(state, next(train_iter))
      pending = agent_lib.add_metrics(pending, metrics)
      interval_steps += 1
      done = step + 1
      last = done == num_steps
      bar.update(1)
      if done % train_cfg.log_every_steps == 0 or last:
        train_metrics = agent_lib.summarize(pending)
        elapsed = time.perf_counter() - interval_start
        train_metrics["windows_per_second"] = interval_steps * batch_size / elapsed
        train_metrics["steps_per_second"] = interval_steps / elapsed
        writer.write_scalars(done, train_metrics, "train")
        message = skipped_steps_message(train_metrics, interval_steps, done)
        if message:
          logging.warning(message)
        bar.set_postfix(loss=f"{train_metrics['loss']:.4g}",
                        acc=f"{train_metrics['accuracy']:.3f}")
        pending, interval_start, interval_steps = None, time.perf_counter(), 0
      if train_cfg.eval_every_steps and (done % train_cfg.eval_every_steps == 0 or last):
        eval_metrics = evaluate_offline(eval_step, state, config, mesh)
        writer.write_scalars(done, eval_metrics, "eval")
      ckpt_metrics = None
      if evaluator is not None and ((sim_every and done % sim_every == 0) or last):
        sim_result = evaluator(jax.device_get(state.variables), done)
        scalars = result_scalars(sim_result)
        writer.write_scalars(done, scalars, "sim")
        ckpt_metrics = {checkpointing.BEST_METRIC: scalars["success"]}
      if done % train_cfg.checkpoint_every_steps == 0 or last or ckpt_metrics:
        checkpointer.save(state, train_iter.global_state(), ckpt_metrics)
  finally:
    bar.close()
    train_iter.close()
    writer.close()
    checkpointer.wait()
    best_step = checkpointer.best_step()
    checkpointer.close()
  return TrainResult(
      step=int(jax.device_get(state.step)), train_metrics=train_metrics,
      eval_metrics=eval_metrics, sim_result=sim_result, workdir=workdir,
      log_dir=writer.log_dir, checkpoint_dir=checkpointer.directory,
      best_step=best_step)
