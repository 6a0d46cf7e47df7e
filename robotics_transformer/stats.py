"""Success rates with 95% confidence intervals (no TF counterpart: the paper reports plain
percentages).

- One skill (or level): ``k`` successes in ``n`` episodes, Wilson score interval (good
  coverage also at small ``n`` and at rates near 0 or 1, where the normal interval collapses).
- A suite: the paper's "skill-weighted average" (App. D): the mean of the per-skill rates,
  each skill weighted equally however many episodes it had. Its interval is the Wilson
  interval of that mean with the stratified design's effective sample size
  ``n_eff = 1 / sum_s (w_s^2 / n_s)`` (with equal episodes per skill this is the total
  episode count, and the interval is the pooled Wilson interval).

A contracts-floor module (docs/conventions.md, "Layers"): the simulator's expert check, the
evaluation and the training curves all report these intervals, and the simulator sits below
the evaluation.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

Z_95 = 1.959963984540054  # the standard normal's 97.5% quantile


@dataclasses.dataclass(frozen=True)
class Rate:
  """A success rate with its 95% interval: ``successes`` of ``episodes``."""
  successes: int
  episodes: int
  rate: float
  low: float
  high: float

  def to_dict(self) -> dict[str, float | int]:
    return dataclasses.asdict(self)


def _wilson(p: float, n: float, z: float) -> tuple[float, float]:
  denom = 1.0 + z * z / n
  centre = (p + z * z / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
  return max(0.0, centre - half), min(1.0, centre + half)


def wilson_interval(successes: int, episodes: int, z: float = Z_95) -> tuple[float, float]:
  """Wilson score interval of a binomial proportion (``(0, 1)`` when there are no episodes)."""
  if not 0 <= successes <= episodes:
    raise ValueError(f"need 0 <= successes <= episodes, got {successes} of {episodes}")
  if episodes == 0:
    return 0.0, 1.0
  return _wilson(successes / episodes, episodes, z)


def binomial_rate(successes: int, episodes: int) -> Rate:
  """:class:`Rate` of ``successes`` out of ``episodes`` with the Wilson interval."""
  low, high = wilson_interval(successes, episodes)
  rate = successes / episodes if episodes else float("nan")
  return Rate(int(successes), int(episodes), rate, low, high)


def skill_weighted_rate(per_skill: Mapping[str, tuple[int, int]], z: float = Z_95) -> Rate:
  """The mean of per-skill rates (``skill -> (successes, episodes)``, skills with no episodes
  left out) with the effective-sample-size Wilson interval of the module docstring."""
  for skill, (k, n) in per_skill.items():
    if not 0 <= k <= n:
      raise ValueError(f"skill {skill!r}: need 0 <= successes <= episodes, got {k} of {n}")
  strata = [(k, n) for k, n in per_skill.values() if n > 0]
  if not strata:
    return Rate(0, 0, float("nan"), 0.0, 1.0)
  w = 1.0 / len(strata)
  rate = sum(w * k / n for k, n in strata)
  n_eff = 1.0 / sum(w * w / n for _, n in strata)
  low, high = _wilson(rate, n_eff, z)
  return Rate(sum(k for k, _ in strata), sum(n for _, n in strata), rate, low, high)
