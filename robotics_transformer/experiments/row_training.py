"""Training rows of the model-comparison benchmarks (``benchmarks/paper_table.py``,
``benchmarks/heterogeneous_data.py``): the compute scales, the demos a scale collects, the
training config of one model row on a given dataset mixture, training (or resuming) a row and
loading its policy, and the policy's action-token metrics on held-out demos.

Every row of a comparison trains with the same data, batch, steps and seed through
``train_lib.loop.train_and_evaluate``; only the model row (``configs/ablations.py``) and the
datasets differ. The policy checks and latency are in ``evaluation.comparison``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence

import jax
import ml_collections

from robotics_transformer.configs import ablations
from robotics_transformer.sequence_agent import sequence_agent as agent_lib
from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy, load_policy
from robotics_transformer.sim import collect
from robotics_transformer.sim.tasks import Task
from robotics_transformer.train_lib import loop, sharding


@dataclasses.dataclass(frozen=True)
class Scale:
  """A compute budget of a comparison.

  Attributes:
    base: the base model size (``configs/training.py``: "tiny" or "rt1").
    height, width: image size of the demos, the model input and the evaluation renders.
    tasks: the demo tasks (``sim.suites.parse_tasks`` spec) of the paper table.
    demos: scripted-expert demos to collect (per dataset).
    steps, batch_size: training steps and global batch (windows).
    episodes: evaluation episodes per suite level.
    num_worlds: simulated worlds in parallel in the evaluation (and the collection, unless
      ``collect_worlds`` is set).
    labels, schedule: the demos' action labels and task schedule (``sim.collect``).
    collect_worlds: simulated worlds in parallel in the collection (0: ``num_worlds``).
  """
  base: str
  height: int
  width: int
  tasks: str
  demos: int
  steps: int
  batch_size: int
  episodes: int
  num_worlds: int
  labels: str = "executed"
  schedule: str = "tasks"
  collect_worlds: int = 0


SCALES = {
    "cpu": Scale("tiny", 64, 80, "pick", demos=48, steps=100, batch_size=4, episodes=2,
                 num_worlds=8),
    "gpu": Scale("rt1", 256, 320, "seen", demos=1024, steps=3000, batch_size=64, episodes=48,
                 num_worlds=48),
    # The GPU recipe's model and data (configs/training.py:small, the first RT-1 that succeeds)
    # at a budget that fits three rows in one session's device time: 4x its demos, half its
    # steps (the recipe's run stopped improving on held-out demos at 2,000 steps of 2,048).
    "small": Scale("small", 128, 160, "seen", demos=8192, steps=3000, batch_size=128,
                   episodes=64, num_worlds=256, labels="intended", schedule="skills",
                   collect_worlds=512),
}


def collect_scale_demos(out_dir: str, tasks: Sequence[Task], num_demos: int, scale: Scale, *,
                        seed: int, progress: bool = False, **options) -> collect.CollectResult:
  """``sim.collect.collect_demos`` of ``num_demos`` episodes of ``tasks`` into ``out_dir`` at
  ``scale``: its image size, action labels, task schedule and collection worlds
  (``collect_worlds``, else ``num_worlds``); resumes a collection there.

  Args:
    options: further ``collect_demos`` arguments (e.g. ``name``, ``action_convention``).
  """
  return collect.collect_demos(
      out_dir, tasks, num_demos, num_worlds=scale.collect_worlds or scale.num_worlds,
      height=scale.height, width=scale.width, seed=seed, labels=scale.labels,
      schedule=scale.schedule, progress=progress, **options)


def training_config(model_row: str, scale: Scale,
                    datasets: Mapping[str, ml_collections.ConfigDict], *, steps: int = 0,
                    batch_size: int = 0, seed: int = 0, pretrained_efficientnet: str = "",
                    held_out_instructions: Sequence[str] = (),
                    checkpoint_every: int = 0) -> ml_collections.ConfigDict:
  """The training config of ``model_row`` (``ablations.ROWS``) at ``scale`` on ``datasets``.

  Args:
    model_row: a row of ``configs/ablations.py`` (e.g. "rt1").
    scale: the compute budget (image size, base model, default steps and batch).
    datasets: label -> ``data.config.dataset_config(...)`` (the training mixture; weights are
      the datasets' own).
    steps, batch_size: override the scale's (0: the scale's).
    seed: training seed (initialisation, dropout, data order).
    pretrained_efficientnet: ``convert_keras`` output for the rows in
      ``ablations.PRETRAINED_ROWS``.
    held_out_instructions: instructions no training batch may contain.
    checkpoint_every: training checkpoint cadence in steps (0: only at the last step); a run
      killed mid-training (e.g. by a time-limited GPU call) resumes from its last checkpoint.

  Returns:
    A config for ``train_lib.loop.train_and_evaluate``: the simulator demo source, periodic
    evaluation and the in-loop sim evaluation off; checkpoints every ``checkpoint_every``
    steps and at the last step.
  """
  if checkpoint_every < 0:
    raise ValueError(f"checkpoint_every: expected >= 0 (0: at the last step only), got "
                     f"{checkpoint_every}")
  if not datasets:
    raise ValueError("datasets: expected at least one {label: dataset_config(...)}, got none")
  config = ablations.training_config(model_row, scale.base, pretrained_efficientnet)
  config.demo_data.enabled = False
  config.data.datasets = ml_collections.ConfigDict(dict(datasets))
  config.data.held_out_instructions = tuple(held_out_instructions)
  config.data.batch_size = batch_size or scale.batch_size
  config.data.image_height, config.data.image_width = scale.height, scale.width
  config.model.image_height, config.model.image_width = scale.height, scale.width
  t = config.train
  t.num_train_steps = steps or scale.steps
  t.seed = seed
  t.log_every_steps = max(1, t.num_train_steps // 20)
  t.checkpoint_every_steps = min(checkpoint_every or t.num_train_steps, t.num_train_steps)
  t.eval_every_steps = 0
  t.async_checkpointing = False
  config.sim_eval.every_steps = 0
  return config


@dataclasses.dataclass
class TrainedModel:
  """A trained (or resumed) row: its policy and what the training reported."""
  policy: SequencePolicy
  train_s: float           # wall time of this call (a resumed, finished run: seconds)
  steps: int
  final_loss: float | None
  config: ml_collections.ConfigDict


def train_model(config: ml_collections.ConfigDict, workdir: str, *,
                progress: bool = False) -> TrainedModel:
  """Trains ``config`` in ``workdir`` (resuming a run there; a finished run is only loaded)
  and loads the final checkpoint's policy."""
  start = time.perf_counter()
  trained = loop.train_and_evaluate(config, workdir, progress=progress)
  train_s = time.perf_counter() - start
  return TrainedModel(policy=load_policy(workdir), train_s=train_s, steps=trained.step,
                      final_loss=trained.train_metrics.get("loss"), config=config)


def offline_metrics(policy: SequencePolicy, config: ml_collections.ConfigDict,
                    datasets: Mapping[str, ml_collections.ConfigDict], *,
                    fed_back: bool = False) -> dict[str, float]:
  """The network's action-token ``accuracy``, ``cross_entropy`` and ``bin_error/world_vector``
  (mean distance in bins of the predicted arm-translation tokens to the labels; the reach's
  precision, which exact-bin accuracy hides) in inference mode (the training loop's offline
  evaluation) over one pass of the eval splits of ``datasets``.

  Args:
    policy: the trained policy (its network and variables are used).
    config: its training config (``config.data`` gives window length, image size, batch).
    datasets: label -> ``data.config.dataset_config(...)`` to evaluate on (e.g. one domain's).
    fed_back: also ``last_frame/accuracy``, the windows' last frames with the demo's actions
      fed (teacher forcing), and ``fed_back/accuracy``, the same frames decoded in closed loop
      with the network's own actions fed back (``sequence_agent.fed_back_metrics``; T more
      inference steps per window).
  """
  if not datasets:
    raise ValueError("datasets: expected at least one {label: dataset_config(...)}, got none")
  eval_config = ml_collections.ConfigDict(config.to_dict())
  eval_config.data.datasets = ml_collections.ConfigDict(dict(datasets))
  eval_config.train.eval_num_batches = None  # one full pass
  network = policy.network

  def step(variables, batch):
    """The training loop's offline evaluation with the free eval step (no optimiser)."""
    metrics = agent_lib.eval_step(network, variables, batch)
    if fed_back:
      metrics = {**metrics, **agent_lib.fed_back_metrics(network, variables, batch)}
    return metrics

  metrics = loop.evaluate_offline(jax.jit(step), policy.variables, eval_config,
                                  sharding.make_mesh())
  if fed_back:
    metrics["last_frame/accuracy"] = metrics[
        f"accuracy/step_{config.data.time_sequence_length - 1}"]
  return {k: metrics[k] for k in ("accuracy", "cross_entropy", "bin_error/world_vector",
                                  "last_frame/accuracy", "fed_back/accuracy") if k in metrics}
