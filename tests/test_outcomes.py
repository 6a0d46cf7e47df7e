"""Failure-mode rules against a plain-Python reference over a grid of cases."""

import itertools

import jax.numpy as jnp
import numpy as np

from robotics_transformer.evaluation import outcomes


def _reference(success, invalid, terminated, task_move, other_objects, other_drawers,
               moved_target, not_held, not_released):
  if success:
    return "success"
  if invalid:
    return "invalid_action"
  if moved_target:
    return "moved_target_instead"
  if not_held:
    return "not_held"
  if not_released:
    return "not_released"
  other = max(other_objects, other_drawers)
  if (other_objects > 0.04 or other_drawers > 0.03) and other > task_move:
    return "wrong_object"
  if terminated:
    return "terminated_early"
  return "timeout_no_progress" if task_move < 0.02 else "timeout_progress"


def test_failure_mode_grid():
  cases = list(itertools.product([False, True], [False, True], [False, True],
                                 [0.0, 0.01, 0.05, 0.3], [0.0, 0.035, 0.1], [0.0, 0.05],
                                 [False, True], [False, True], [False, True]))
  cols = [jnp.asarray(c) for c in zip(*cases)]
  got = np.asarray(outcomes.failure_mode(*cols))
  expected = [outcomes.FAILURE_MODES.index(_reference(*c)) for c in cases]
  np.testing.assert_array_equal(got, expected)
  assert set(got.tolist()) == set(range(len(outcomes.FAILURE_MODES)))
