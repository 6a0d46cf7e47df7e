"""Wilson intervals against values computed by hand and by a root-finding reference, and the
skill-weighted suite rate."""

import math

import numpy as np
import pytest

from robotics_transformer import stats


def _wilson_by_root_finding(k, n, z=stats.Z_95):
  """The Wilson interval's definition: the p where |p_hat - p| = z sqrt(p (1 - p) / n),
  found by bisection on each side of p_hat."""
  p_hat = k / n
  f = lambda p: abs(p_hat - p) - z * math.sqrt(p * (1 - p) / n)  # noqa: E731

  def bisect(lo, hi):  # f(lo) > 0 >= f(hi) or the reverse
    for _ in range(200):
      mid = 0.5 * (lo + hi)
      if (f(mid) > 0) == (f(lo) > 0):
        lo = mid
      else:
        hi = mid
    return 0.5 * (lo + hi)
  low = 0.0 if k == 0 else bisect(0.0, p_hat)
  high = 1.0 if k == n else bisect(1.0, p_hat)
  return low, high


@pytest.mark.parametrize("k,n", [(0, 1), (1, 1), (3, 10), (7, 10), (50, 100), (97, 100),
                                 (0, 30), (30, 30)])
def test_wilson_matches_its_definition(k, n):
  np.testing.assert_allclose(stats.wilson_interval(k, n), _wilson_by_root_finding(k, n),
                             atol=1e-9)


def test_wilson_known_value():
  # 8 of 10: the textbook Wilson 95% interval is (0.490, 0.943).
  low, high = stats.wilson_interval(8, 10)
  assert round(low, 3) == 0.490 and round(high, 3) == 0.943


def test_wilson_zero_successes_by_hand():
  # k = 0: the interval is [0, z^2 / (n + z^2)]; 0 of 8 -> upper 3.8415 / 11.8415 = 0.32441.
  low, high = stats.wilson_interval(0, 8)
  assert low == 0.0 and high == pytest.approx(0.32441, abs=1e-5)


def test_wilson_matches_scipy():
  binomtest = pytest.importorskip("scipy.stats").binomtest
  for k, n in [(0, 8), (1, 8), (8, 10), (48, 50), (16, 16), (3, 97)]:
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose(stats.wilson_interval(k, n), (ci.low, ci.high), atol=1e-12)


def test_binomial_rate_and_errors():
  r = stats.binomial_rate(3, 4)
  assert (r.successes, r.episodes, r.rate) == (3, 4, 0.75) and r.low < 0.75 < r.high
  assert stats.wilson_interval(0, 0) == (0.0, 1.0)
  assert math.isnan(stats.binomial_rate(0, 0).rate)
  with pytest.raises(ValueError):
    stats.wilson_interval(5, 4)
  with pytest.raises(ValueError, match="skill 'pick'"):
    stats.skill_weighted_rate({"pick": (3, 2)})


def test_skill_weighted_rate():
  # Equal episodes per skill: the mean of the rates, and the pooled Wilson interval.
  r = stats.skill_weighted_rate({"pick": (9, 10), "open": (5, 10), "knock": (0, 0)})
  assert r.rate == pytest.approx(0.7) and r.episodes == 20 and r.successes == 14
  np.testing.assert_allclose((r.low, r.high), stats.wilson_interval(14, 20), atol=1e-12)
  # Unequal: skills count equally, not episodes; the effective n is 1 / sum(w^2 / n_s).
  r = stats.skill_weighted_rate({"pick": (10, 10), "open": (0, 2)})
  assert r.rate == pytest.approx(0.5)
  n_eff = 1 / (0.25 / 10 + 0.25 / 2)
  z = stats.Z_95
  centre = (0.5 + z * z / (2 * n_eff)) / (1 + z * z / n_eff)
  half = z * math.sqrt(0.25 / n_eff + z * z / (4 * n_eff ** 2)) / (1 + z * z / n_eff)
  np.testing.assert_allclose((r.low, r.high), (centre - half, centre + half), atol=1e-12)
  # The interval always holds the point estimate, also with one episode per skill.
  r = stats.skill_weighted_rate({"a": (1, 1), "b": (1, 1)})
  assert r.low < r.rate <= r.high == 1.0
  assert math.isnan(stats.skill_weighted_rate({}).rate)
