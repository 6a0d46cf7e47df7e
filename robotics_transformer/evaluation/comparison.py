"""Shared pieces of the model-comparison benchmarks (``benchmarks/paper_table.py``,
``benchmarks/heterogeneous_data.py``): the compute scales, the training config of one model row
on a given dataset mixture, training (or resuming) a row and loading its policy, the policy's
action-token metrics on held-out demos, and its per-step latency.

Every row of a comparison trains with the same data, batch, steps and seed through
``train_lib.loop.train_and_evaluate``; only the model row (``configs/ablations.py``) and the
datasets differ.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Mapping, Sequence

import jax
import ml_collections
import numpy as np
import optax

from robotics_transformer.configs import ablations
from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy, load_policy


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
    num_worlds: simulated worlds in parallel (collection and evaluation).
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


SCALES = {
    "cpu": Scale("tiny", 64, 80, "pick", demos=48, steps=100, batch_size=4, episodes=2,
                 num_worlds=8),
    "gpu": Scale("rt1", 256, 320, "seen", demos=1024, steps=3000, batch_size=64, episodes=48,
                 num_worlds=48),
}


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
  from robotics_transformer.train_lib import loop  # pylint: disable=g-import-not-at-top
  start = time.perf_counter()
  trained = loop.train_and_evaluate(config, workdir, progress=progress)
  train_s = time.perf_counter() - start
  return TrainedModel(policy=load_policy(workdir), train_s=train_s, steps=trained.step,
                      final_loss=trained.train_metrics.get("loss"), config=config)


def offline_metrics(policy: SequencePolicy, config: ml_collections.ConfigDict,
                    datasets: Mapping[str, ml_collections.ConfigDict]) -> dict[str, float]:
  """The network's action-token ``accuracy`` and ``cross_entropy`` (inference mode, the
  training loop's offline evaluation) over one pass of the eval splits of ``datasets``.

  Args:
    policy: the trained policy (its network and variables are used).
    config: its training config (``config.data`` gives window length, image size, batch).
    datasets: label -> ``data.config.dataset_config(...)`` to evaluate on (e.g. one domain's).
  """
  from robotics_transformer.sequence_agent import sequence_agent as agent_lib  # pylint: disable=g-import-not-at-top
  from robotics_transformer.train_lib import loop, sharding  # pylint: disable=g-import-not-at-top
  if not datasets:
    raise ValueError("datasets: expected at least one {label: dataset_config(...)}, got none")
  eval_config = ml_collections.ConfigDict(config.to_dict())
  eval_config.data.datasets = ml_collections.ConfigDict(dict(datasets))
  eval_config.train.eval_num_batches = None  # one full pass
  # The training loop's own eval step; it reads only the state's params and batch_stats, so
  # an optimiser-less agent and state serve.
  agent = agent_lib.SequenceAgent(policy.network, optax.identity(), optax.constant_schedule(0.0))
  state = agent.init_state(policy.variables, jax.random.PRNGKey(0))
  metrics = loop._evaluate_offline(  # pylint: disable=protected-access
      jax.jit(agent.eval_step), state, eval_config, sharding.make_mesh())
  return {k: metrics[k] for k in ("accuracy", "cross_entropy") if k in metrics}


def random_observation(policy: SequencePolicy, batch: int = 1) -> dict:
  """A fixed random observation of the policy's input shapes (uint8 image, f32 embedding)."""
  h, w, _ = policy.image_shape
  rng = np.random.default_rng(0)
  return {"image": jax.numpy.asarray(rng.integers(0, 256, (batch, h, w, 3), dtype=np.uint8)),
          "natural_language_embedding": jax.numpy.asarray(rng.normal(size=(batch, 512)),
                                                          jax.numpy.float32)}


def _logits(got_info: dict, want_info: dict) -> tuple[np.ndarray, np.ndarray] | str:
  """Both steps' ``action_logits`` as float64 arrays of one shape, or why they cannot be
  compared."""
  if "action_logits" not in got_info or "action_logits" not in want_info:
    return "no action_logits to compare"
  got_logits = np.asarray(got_info["action_logits"], np.float64)
  want_logits = np.asarray(want_info["action_logits"], np.float64)
  if got_logits.shape != want_logits.shape:
    return f"action_logits shapes differ ({got_logits.shape} vs {want_logits.shape})"
  return got_logits, want_logits


def _near_tie_flips(logits: tuple[np.ndarray, np.ndarray] | str, got_info: dict,
                    want_info: dict, rtol: float = 1e-3) -> str | None:
  """None when the two steps' ``logits`` (``_logits``) agree to ``rtol`` of their scale and
  every token where their ``action_tokens`` differ is a near-tie of both logit rows; else why
  not."""
  if isinstance(logits, str):
    return logits
  got_logits, want_logits = logits
  tol = rtol * max(1.0, float(np.abs(want_logits).max()))
  worst = float(np.abs(got_logits - want_logits).max())
  if worst > tol:
    return f"action_logits differ by up to {worst:.3g} (tolerance {tol:.3g})"
  got_tokens = np.asarray(got_info["action_tokens"])
  want_tokens = np.asarray(want_info["action_tokens"])
  for index in map(tuple, np.argwhere(got_tokens != want_tokens).tolist()):
    a, b = int(got_tokens[index]), int(want_tokens[index])
    for row in (got_logits[index], want_logits[index]):
      if abs(row[a] - row[b]) > tol:
        return (f"token {index} differs ({a} vs {b}) and is not a near-tie "
                f"(logit gap {abs(row[a] - row[b]):.3g} > {tol:.3g})")
  return None


@dataclasses.dataclass(frozen=True)
class DispatchComparison:
  """One batch-1 step of a policy against its network's own jitted ``infer_step``.

  Attributes:
    mismatched: the action keys whose values differ beyond the relative tolerance, each
      with both values.
    logit_diff: max |policy - network| ``action_logits`` over their scale (max(1, |logits|));
      None when either side reports no logits (continuous heads, a policy without
      ``step_with_info``).
    flipped_tokens: action tokens that differ (0 without tokens).
    near_tie_failure: None when every difference is a near-tie token flip of agreeing logits
      (``_near_tie_flips``), else why not; None also when nothing is mismatched.
  """
  mismatched: tuple[str, ...]
  logit_diff: float | None
  flipped_tokens: int
  near_tie_failure: str | None

  @property
  def ok(self) -> bool:
    return not self.mismatched or self.near_tie_failure is None


def compare_policy_to_network(policy: SequencePolicy) -> DispatchComparison:
  """Runs ``policy``'s step and ``policy.network``'s ``infer_step`` (both jitted, traced at
  float32 matmul precision) on one random observation and compares them
  (``check_policy_runs_network`` says when the difference is acceptable)."""
  obs, state = random_observation(policy), policy.initial_state(1)
  infer_step = jax.jit(functools.partial(policy.network.apply, method="infer_step"))
  with jax.default_matmul_precision("float32"):
    if hasattr(policy, "step_with_info"):
      got, _, got_info = policy.step_with_info(state, obs)
    else:
      (got, _), got_info = policy.step(state, obs), {}
    want, _, want_info = infer_step(policy.variables, obs, state)
  mismatched = []
  for key in want:
    got_key = np.asarray(got[key], np.float64)
    want_key = np.asarray(want[key], np.float64)
    scale = max(1.0, float(np.abs(want_key).max(initial=0.0)))
    if not np.allclose(got_key, want_key, rtol=1e-3, atol=1e-5 * scale):
      mismatched.append(f"{key!r} (policy {got_key.tolist()}, network {want_key.tolist()})")
  logits = _logits(got_info, want_info)
  logit_diff = None
  if not isinstance(logits, str):
    got_logits, want_logits = logits
    logit_diff = float(np.abs(got_logits - want_logits).max()
                       / max(1.0, float(np.abs(want_logits).max())))
  flipped = 0
  if "action_tokens" in got_info and "action_tokens" in want_info:
    got_tokens = np.asarray(got_info["action_tokens"])
    want_tokens = np.asarray(want_info["action_tokens"])
    flipped = (int(np.sum(got_tokens != want_tokens)) if got_tokens.shape == want_tokens.shape
               else int(max(got_tokens.size, want_tokens.size)))
  failure = _near_tie_flips(logits, got_info, want_info) if mismatched else None
  return DispatchComparison(tuple(mismatched), logit_diff, flipped, failure)


def check_policy_runs_network(policy: SequencePolicy) -> None:
  """Raises unless ``policy.step`` gives the network's own ``infer_step`` actions (a policy
  that calls ``TransformerNetwork.infer_step`` on a subclass would silently decode an
  auto-regressive or continuous model as RT-1).

  Both sides are jitted and traced with float32 matmuls (``jax.default_matmul_precision``);
  on a GPU two compilations of one network can still round differently (autotuned kernels),
  enough to flip an arg-max token where two bins tie (a trained rt1 row failed an exact
  version of this check on 'world_vector' on an H200). Actions that differ are therefore
  accepted only when the policy reports its step's ``action_logits``/``action_tokens``
  (``step_with_info``), the logits agree with the network's to 1e-3 of their scale and each
  differing token is a near-tie (``_near_tie_flips``). Continuous actions get the same
  relative tolerance.
  """
  comparison = compare_policy_to_network(policy)
  if not comparison.ok:
    raise RuntimeError(f"SequencePolicy.step of {type(policy.network).__name__} differs from "
                       f"its infer_step on {', '.join(comparison.mismatched)}; "
                       f"{comparison.near_tie_failure}: the policy does "
                       "not dispatch to the network's own infer_step")


def latency_ms(policy: SequencePolicy, iters: int) -> float:
  """p50 wall time (ms) of one jitted policy step at batch 1 (after 3 warm-up steps)."""
  if iters < 1:
    raise ValueError(f"iters: expected >= 1, got {iters}")
  obs = random_observation(policy)
  state, times = policy.initial_state(1), []
  for i in range(iters + 3):
    start = time.perf_counter()
    actions, state = policy.step(state, obs)
    jax.block_until_ready((actions, state))
    if i >= 3:
      times.append(time.perf_counter() - start)
  return 1000 * float(np.median(times))
