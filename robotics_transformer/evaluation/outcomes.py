"""Per-episode outcome and failure mode, judged on the privileged state (pure jnp, batched).

Failure modes, in priority order (the first that applies):

- ``success``.
- ``invalid_action``: the policy sent NaN/Inf (the env ends such worlds at once).
- ``moved_target_instead``: move X near Y / place X into a bowl: the target (Y, the bowl)
  moved more than ``layout.TARGET_MAX_DRIFT`` and more than X (e.g. Y brought next to X,
  the bowl held over or put on X).
- ``not_held``: pick: the object was lifted but is not held between the fingers (scooped
  onto or hooked by the hand).
- ``not_released``: the object reached the skill's goal pose but still touches the gripper
  or is still moving (held just above the surface, pressed down, not let go).
- ``wrong_object``: a non-task object moved more than ``WRONG_OBJECT_MIN`` (or a non-task
  drawer by more than ``WRONG_DRAWER_MIN``), and more than the task's own object/drawer.
- ``terminated_early``: the policy sent terminate before succeeding.
- ``timeout_no_progress``: the step limit ran out and the task's object/drawer hardly moved
  (under ``PROGRESS_MIN``).
- ``timeout_progress``: the step limit ran out after the task object/drawer moved.

The last three read :func:`robotics_transformer.sim.success.judge` on the episode's final
(settled) state. An episode still running when the rollout stopped (only when a rollout is
shorter than the task's step limit, which the evaluation refuses) is judged on its last state
without settling.
"""

from __future__ import annotations

import jax.numpy as jnp

from robotics_transformer.sim.env import ClassroomEnv, EnvState
from robotics_transformer.sim.success import judge

FAILURE_MODES = ("success", "invalid_action", "moved_target_instead", "not_held",
                 "not_released", "wrong_object", "terminated_early", "timeout_no_progress",
                 "timeout_progress")
WRONG_OBJECT_MIN = 0.04    # metres an untouched object may drift (pushes, settling)
WRONG_DRAWER_MIN = 0.03    # metres a non-task drawer may move
PROGRESS_MIN = 0.02        # metres the task object/drawer must move to count as progress


def _rows(x: jnp.ndarray, index: jnp.ndarray) -> jnp.ndarray:
  """x[n, index[n]] (index -1: zeros)."""
  picked = jnp.take_along_axis(x, jnp.maximum(index, 0)[:, None], axis=1)[:, 0]
  return jnp.where(index >= 0, picked, 0.0)


def failure_mode(success: jnp.ndarray, invalid_action: jnp.ndarray, terminated: jnp.ndarray,
                 task_move: jnp.ndarray, other_objects: jnp.ndarray,
                 other_drawers: jnp.ndarray, moved_target_instead: jnp.ndarray,
                 not_held: jnp.ndarray, not_released: jnp.ndarray) -> jnp.ndarray:
  """int32 index into ``FAILURE_MODES`` by the rules of the module docstring ([N] inputs:
  bools, the largest displacements of the task's object/drawer, of any other present object
  and of any other drawer, in metres, and the judge's ``moved_target_instead``,
  ``not_held`` and ``not_released``)."""
  wrong = ((other_objects > WRONG_OBJECT_MIN) | (other_drawers > WRONG_DRAWER_MIN)) & (
      jnp.maximum(other_objects, other_drawers) > task_move)
  rules = [success, invalid_action, moved_target_instead, not_held, not_released, wrong,
           terminated, task_move < PROGRESS_MIN]
  return jnp.select(rules, list(range(len(rules))),
                    default=len(rules)).astype(jnp.int32)


def episode_outcomes(env: ClassroomEnv, initial: EnvState, final: EnvState
                     ) -> dict[str, jnp.ndarray]:
  """Outcome of each world's episode from its first and last state.

  Returns [N] arrays: ``success`` (bool), ``mode`` (int32 index into ``FAILURE_MODES``),
  ``terminated``, ``truncated`` (not ended by the env when the rollout stopped),
  ``task_displacement`` and ``other_displacement`` (metres).
  """
  t = env.table
  task = final.task_id
  obj, target, drawer = t.object[task], t.target_object[task], t.drawer[task]
  start, end = env.privileged(initial), env.privileged(final)
  n_objects = end.object_pos.shape[1]

  moved = jnp.linalg.norm(end.object_pos - final.setup.initial_pos, axis=-1)   # [N, O]
  slid = jnp.abs(end.drawer_opening - start.drawer_opening)                    # [N, 3]
  ids = jnp.arange(n_objects)[None]
  task_objects = (ids == obj[:, None]) | (ids == target[:, None])
  task_drawer = jnp.arange(slid.shape[1])[None] == drawer[:, None]
  task_move = jnp.maximum(jnp.maximum(_rows(moved, obj), _rows(moved, target)),
                          _rows(slid, drawer))
  other_objects = jnp.max(jnp.where(task_objects | ~final.setup.present, 0.0, moved), -1)
  other_drawers = jnp.max(jnp.where(task_drawer, 0.0, slid), -1)

  truncated = ~final.done
  verdict = judge(end, t.skill[task], obj, target, drawer, final.setup.initial_pos)
  success = jnp.where(truncated, verdict.success, final.success)
  terminated = final.terminated & ~truncated
  # A finished world is frozen at its judged (settled) state, so the judge re-reads that
  # state; only the contacts come from the shared buffer of the batch's last physics step
  # (which ran the frozen world forward from that state and discarded it). The flags are
  # masked by the env's latched success so they never contradict it.
  failed = ~success
  mode = failure_mode(success, final.invalid_action, terminated, task_move, other_objects,
                      other_drawers, failed & verdict.moved_target_instead,
                      failed & verdict.not_held, failed & verdict.not_released)
  return {"success": success, "mode": mode, "terminated": terminated, "truncated": truncated,
          "task_displacement": task_move,
          "other_displacement": jnp.maximum(other_objects, other_drawers)}
