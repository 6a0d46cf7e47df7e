"""Checks of a trained policy shared by the benchmarks (``benchmarks/paper_table.py``,
``benchmarks/policy_dispatch.py``): does its step dispatch to its network's own
``infer_step``, and its per-step latency. The comparison's training rows are
``experiments.row_training``.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import numpy as np

from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy, random_observation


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
