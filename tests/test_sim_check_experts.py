"""The expert checker's confidence interval: the one Wilson interval (robotics_transformer.stats),
with values computed by hand."""

import pytest

from robotics_transformer import stats
from robotics_transformer.sim import check_experts


def test_uses_the_one_wilson_interval():
  assert check_experts.wilson_interval is stats.wilson_interval


def test_wilson_interval_known_values():
  # 95% Wilson intervals: 16/16 -> [0.806, 1.0]; 48/50 -> [0.865, 0.989].
  lo, hi = check_experts.wilson_interval(16, 16)
  assert lo == pytest.approx(0.8064, abs=1e-3) and hi == pytest.approx(1.0)
  lo, hi = check_experts.wilson_interval(48, 50)
  assert lo == pytest.approx(0.8654, abs=1e-3) and hi == pytest.approx(0.9890, abs=1e-3)
  assert check_experts.wilson_interval(0, 0) == (0.0, 1.0)
