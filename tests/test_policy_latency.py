"""benchmarks/policy_latency.py: the inference levers as table axes."""

import os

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
  assert "| float32 | folded | off | - | cached | 1 |" in text
  assert "Modes cached, rewindow give identical action tokens: " in text
  assert "Folded policy's check-episode tokens equal to the unfolded policy's: " in text
  assert "float32 off: 100.0%" in text


def test_a_bfloat16_policy_is_timed_with_its_parameters_cast_in_the_step_and_once(policy_latency):
  rows = policy_latency.latency_rows("tiny", ["bfloat16"], [1], [1], ["cached"], iters=2,
                                     budget_s=0.0, command_buffers=("off",),
                                     parameter_casts=("in_step", "once"))
  assert [(r["parameters"], r["mode"]) for r in rows] == [("in_step", "cached"),
                                                          ("once", "cached")]
  assert all(r["steps"] == 2 and "error" not in r for r in rows)
  text = policy_latency.markdown(rows, [], "header")
  assert "| bfloat16 | unfolded | off | once | cached | 1 |" in text


def test_unknown_lever_is_a_usage_error(policy_latency, capsys):
  with pytest.raises(SystemExit):
    policy_latency.main(["--batch_norm=fused"])
  assert "--batch_norm: unknown ['fused']" in capsys.readouterr().err


def test_profile_steps_append_where_the_step_time_goes(policy_latency, tmp_path):
  rows = policy_latency.latency_rows("tiny", ["float32"], [1], [1], ["cached"], iters=2,
                                     budget_s=0.0, profile_steps=3, profile_dir=str(tmp_path))
  profile = rows[0]["profile"]
  assert profile["steps"] == 3 and profile["compute"] == "host"
  assert 0 < profile["busy_ms"] <= 1.05 * profile["wall_ms"]
  # One policy step of the tiny network runs hundreds of XLA instructions (its EfficientNet
  # alone has dozens of convolutions, each with its batch norm and activation).
  assert profile["events_per_step"] > 100
  assert profile["trace"].startswith(str(tmp_path)) and os.path.exists(profile["trace"])
  text = policy_latency.markdown(rows, [], "header")
  assert "float32 unfolded defaults parameters - cached batch 1: 3 traced steps" in text


def test_roofline_columns_follow_their_formulas(policy_latency):
  rows = policy_latency.latency_rows("tiny", ["float32"], [2], [2], ["cached"], iters=2,
                                     budget_s=0.0, with_bounds=True, peaks=(0.5, 10.0))
  (row,) = rows
  # FLOPs at 0.5 TFLOP/s and bytes at 10 GB/s, each over the measured p50 step.
  assert row["gflop"] > 0 and row["gb"] > 0 and (row["peak_tflops"], row["peak_gbps"]) == (
      0.5, 10.0)
  assert row["bandwidth_bound_ms"] == pytest.approx(row["gb"] / 10 * 1e3)
  assert row["bandwidth_use"] == pytest.approx(row["bandwidth_bound_ms"] / row["p50_ms"])
  assert row["mfu"] == pytest.approx(row["gflop"] / 500 / (row["p50_ms"] / 1e3))
  text = policy_latency.markdown(rows, [], "header")
  assert "| float32 | unfolded | defaults | - | cached | 2 | " in text.split("| bandwidth use |")[1]


def test_profile_steps_without_a_folder_is_a_usage_error(policy_latency, capsys):
  with pytest.raises(SystemExit):
    policy_latency.main(["--profile_steps=3"])
  assert "--profile_dir: expected a folder with --profile_steps > 0, got none" in (
      capsys.readouterr().err)


@pytest.mark.slow  # compiles the simulator's scan with a policy in it: ~1-2 min on 2 cores
def test_the_evaluation_loop_runs_the_policy_in_the_requested_dtype(policy_latency):
  """The loop's policy computes in the dtype asked for, not in the config's float32."""
  pytest.importorskip("mujoco.mjx", reason="the evaluation loop needs the simulator")
  sims = policy_latency.sim_rows("tiny", worlds=2, steps=2, dtypes=["bfloat16"])
  assert [s["agent"] for s in sims] == ["RT-1 (tiny, bfloat16)", "random policy"]
  assert all(s["worlds"] == 2 and s["steps"] == 2 and s["control_steps_per_s"] > 0
             for s in sims)
