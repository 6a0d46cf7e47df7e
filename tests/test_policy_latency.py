"""benchmarks/policy_latency.py: the inference levers as table axes."""

import pytest

from benchmark_loading import benchmark_module


@pytest.fixture(scope="module")
def policy_latency():
  with benchmark_module("policy_latency") as module:
    yield module


@pytest.fixture(scope="module")
def rows(policy_latency):
  return policy_latency.latency_rows("tiny", ["float32"], [1], [1], ["cached", "rewindow"], iters=2,
                                     budget_s=0.0, batch_norms=("unfolded", "folded"),
                                     command_buffers=("off",))


def test_one_row_per_lever_combination(rows):
  assert [(r["batch_norm"], r["command_buffers"], r["mode"]) for r in rows] == [
      ("unfolded", "off", "cached"), ("unfolded", "off", "rewindow"),
      ("folded", "off", "cached"), ("folded", "off", "rewindow")]
  assert all(r["steps"] == 2 and r["p50_ms"] > 0 and "error" not in r for r in rows)
  # Re-encoding the window gives the cached policy's tokens, and folding the BatchNorms does not
  # change the greedy tokens of the check episode (random weights, no near-ties at this size).
  assert all(r["modes_agree"] for r in rows)
  assert all(r["tokens_as_unfolded"] == 1.0 for r in rows)


def test_table_names_the_levers(policy_latency, rows):
  text = policy_latency.markdown(rows, [], "header")
  assert "| float32 | folded | off | cached | 1 |" in text
  assert "Modes cached, rewindow give identical action tokens: " in text
  assert "Folded policy's check-episode tokens equal to the unfolded policy's: " in text
  assert "float32 off: 100.0%" in text


def test_unknown_lever_is_a_usage_error(policy_latency, capsys):
  with pytest.raises(SystemExit):
    policy_latency.main(["--batch_norm=fused"])
  assert "--batch_norm: unknown ['fused']" in capsys.readouterr().err
