"""robotics_transformer.profiling: interval unions against a brute-force grid, trace parsing
against hand-written traces, and a real CPU trace whose busy time scales with the work."""

from __future__ import annotations

import gzip
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robotics_transformer import profiling


def grid_union(intervals, resolution=1.0):
  """Brute-force reference: the covered cells of an integer grid."""
  stop = int(max(s + d for s, d in intervals)) + 1
  covered = np.zeros(stop, bool)
  for s, d in intervals:
    covered[int(s):int(s + d)] = True
  return covered.sum() * resolution


@pytest.mark.parametrize("seed", range(5))
def test_busy_us_equals_the_grid_union(seed):
  rng = np.random.default_rng(seed)
  intervals = [(float(s), float(d)) for s, d in zip(rng.integers(0, 200, 40),
                                                    rng.integers(0, 30, 40))]
  assert profiling.busy_us(intervals) == grid_union(intervals)


def test_busy_us_counts_nested_and_touching_intervals_once():
  assert profiling.busy_us([(0, 10), (2, 3), (10, 5), (20, 1)]) == 16
  assert profiling.busy_us([]) == 0


def write_trace(path, events, processes, threads):
  meta = [{"ph": "M", "name": "process_name", "pid": pid, "args": {"name": name}}
          for pid, name in processes.items()]
  meta += [{"ph": "M", "name": "thread_name", "pid": pid, "tid": tid, "args": {"name": name}}
           for (pid, tid), name in threads.items()]
  with gzip.open(path, "wt") as f:
    json.dump({"traceEvents": meta + events}, f)


def test_read_trace_names_each_event_by_process_and_thread(tmp_path):
  path = str(tmp_path / "t.json.gz")
  write_trace(path, [
      {"ph": "X", "pid": 1, "tid": 7, "ts": 5.0, "dur": 2.5, "name": "fusion.1",
       "args": {"hlo_op": "fusion.1", "hlo_module": "jit_f"}},
      {"ph": "X", "pid": 1, "tid": 9, "ts": 6.0, "dur": 1.0, "name": "unnamed_thread"},
      {"ph": "i", "pid": 1, "tid": 7, "ts": 6.0, "name": "instant, not complete"},
  ], {1: "/device:GPU:0"}, {(1, 7): "Stream #7(Compute)"})
  events = profiling.read_trace(path)
  assert events == [
      profiling.Event("/device:GPU:0", "Stream #7(Compute)", "fusion.1", 5.0, 2.5, "fusion.1"),
      profiling.Event("/device:GPU:0", "9", "unnamed_thread", 6.0, 1.0)]


def test_summarize_counts_the_device_streams_per_step():
  ev = profiling.Event
  events = [
      ev("/host:CPU", "python", "PjitFunction", 0, 100),          # dispatch: not compute
      ev("/device:GPU:0", "Stream #7", "conv", 10, 20),
      ev("/device:GPU:0", "Stream #7", "conv", 60, 20),
      ev("/device:GPU:0", "Stream #9", "copy", 70, 20),           # overlaps the second conv
      ev("/device:GPU:0", "Stream #7", "add", 150, 10)]
  p = profiling.summarize(events, steps=2, wall_s=400e-6)
  assert p.compute == "device"
  assert p.wall_ms == pytest.approx(0.2)
  assert p.busy_ms == pytest.approx((20 + 30 + 10) / 1e3 / 2)
  assert p.busy_share == pytest.approx(0.03 / 0.2)
  assert p.events_per_step == 2
  assert [(o.name, o.ms_per_step, o.count_per_step) for o in p.kinds] == [
      ("conv", pytest.approx(0.02), 1.0), ("copy", pytest.approx(0.01), 0.5),
      ("add", pytest.approx(0.005), 0.5)]
  assert profiling.StepProfile.from_dict(json.loads(json.dumps(p.to_dict()))) == p
  assert [(o.name, o.ms_per_step, o.count_per_step, o.mean_us) for o in p.ops] == [
      ("conv", pytest.approx(0.02), 1.0, 20.0), ("copy", pytest.approx(0.01), 0.5, 20.0),
      ("add", pytest.approx(0.005), 0.5, 10.0)]


def test_a_gpu_trace_counts_its_streams_not_the_derived_program_lines():
  ev = profiling.Event
  events = [ev("/device:GPU:0", "XLA Modules", "jit_step", 0, 100),
            ev("/device:GPU:0", "Stream #7(Compute)", "fusion", 10, 20),
            ev("/device:GPU:0", "Stream #8(MemcpyD2H)", "copy", 50, 5)]
  p = profiling.summarize(events, steps=1, wall_s=1e-4)
  assert (p.busy_ms, p.events_per_step) == (pytest.approx(0.025), 2)


def test_summarize_without_a_device_takes_the_host_events_of_xla_instructions():
  ev = profiling.Event
  events = [ev("/host:CPU", "python", "PjitFunction", 0, 100),
            ev("/host:CPU", "worker/1", "ThunkExecutor::Execute (wait)", 0, 100),
            ev("/host:CPU", "worker/1", "ynn_fusion", 10, 30, "ynn_fusion"),
            ev("/host:CPU", "worker/2", "add", 20, 30, "add")]
  p = profiling.summarize(events, steps=1, wall_s=1e-4)
  assert (p.compute, p.busy_ms, p.events_per_step) == ("host", pytest.approx(0.04), 2)
  assert [o.name for o in p.ops] == ["ynn_fusion", "add"]


def test_host_events_are_the_dispatch_and_waits_not_compute_or_python_frames():
  ev = profiling.Event
  events = [
      ev("/host:CPU", "python", "$bench.py:10 step", 0, 400),        # Python tracer frame
      ev("/host:CPU", "python", "PjitFunction(step)", 0, 300),
      ev("/host:CPU", "python", "ExecuteHelper", 50, 200),            # inside PjitFunction
      ev("/host:CPU", "python", "CommonPjRtBuffer::Await", 300, 90),
      ev("/host:CPU", "python", "PjitFunction(step)", 400, 100),
      ev("/device:GPU:0", "Stream #7", "conv", 310, 60)]
  p = profiling.summarize(events, steps=2, wall_s=1e-3)
  assert [(o.name, o.ms_per_step, o.count_per_step, o.mean_us) for o in p.host_ops] == [
      ("PjitFunction(step)", pytest.approx(0.2), 1.0, 200.0),
      ("ExecuteHelper", pytest.approx(0.1), 0.5, 200.0),
      ("CommonPjRtBuffer::Await", pytest.approx(0.045), 0.5, 90.0)]
  assert [o.name for o in p.ops] == ["conv"]
  text = profiling.markdown(p, "cell")
  assert "| host event (nested spans) | ms/step |" in text and "`PjitFunction(step)`" in text
  # A profile of a JSON written before host events were recorded reads back without them.
  old = {k: v for k, v in p.to_dict().items() if k != "host_ops"}
  assert profiling.StepProfile.from_dict(old).host_ops == ()
  # On the CPU the compute events are host events too: they are not listed twice.
  cpu = profiling.summarize([ev("/host:CPU", "python", "PjitFunction(step)", 0, 100),
                             ev("/host:CPU", "worker", "add", 10, 30, "add")], 1, 1e-4)
  assert [o.name for o in cpu.host_ops] == ["PjitFunction(step)"]


@pytest.mark.parametrize("steps, wall_s, key", [(0, 1.0, "steps"), (1, 0.0, "wall_s")])
def test_summarize_refuses_bad_totals(steps, wall_s, key):
  with pytest.raises(ValueError, match=key):
    profiling.summarize([], steps, wall_s)


def test_a_cpu_trace_busy_time_grows_with_the_work(tmp_path):
  b = jnp.asarray(np.random.default_rng(0).normal(size=(768, 768)) / 28, jnp.float32)

  def chain(n):
    def f(x):
      for _ in range(n):  # dependent products: n times the FLOPs, run one after another
        x = jnp.tanh(x @ b)
      return x
    return jax.jit(f)

  x = jnp.ones((768, 768), jnp.float32)
  profiles = {}
  for n in (1, 4):
    f = chain(n)
    f(x).block_until_ready()
    profiles[n] = profiling.profile_steps(lambda f=f: f(x), 4, str(tmp_path / f"n{n}"))
  for p in profiles.values():
    assert p.compute == "host" and p.steps == 4 and p.ops
    assert 0 < p.busy_ms <= p.wall_ms * 1.05
    assert p.trace.endswith("perfetto_trace.json.gz")
  # Four times the instructions, one after another: four times the events, ~4x the busy time.
  assert profiles[4].events_per_step == 4 * profiles[1].events_per_step
  ratio = profiles[4].busy_ms / profiles[1].busy_ms
  assert 2.0 < ratio < 10.0, ratio
  text = profiling.markdown(profiles[4], "chain of 4")
  assert text.startswith("chain of 4: 4 traced steps") and "| event | ms/step |" in text

  # A step of one tiny addition is dispatch-bound: its compute events fill little of its wall
  # time, unlike the matrix products'.
  y = jnp.ones(8)
  add = jax.jit(lambda y: y + 1)
  add(y).block_until_ready()
  tiny = profiling.profile_steps(lambda: add(y), 20, str(tmp_path / "tiny"))
  assert tiny.busy_share < 0.5 < profiles[4].busy_share, (tiny, profiles[4])
  # Where its wall time goes instead: the runtime's dispatch of each call, on the host.
  dispatch = [o for o in tiny.host_ops if o.name.startswith("PjitFunction")]
  assert dispatch and dispatch[0].count_per_step >= 1.0, tiny.host_ops


@pytest.mark.parametrize("name, kind", [
    ("pad_slice_fusion.77", "pad_slice_fusion"), ("loop_add_fusion_3", "loop_add_fusion"),
    ("ynn_fusion", "ynn_fusion"), ("fusion.1.2", "fusion"), ("sm90_xmma_gemm", "sm90_xmma_gemm"),
    ("123", "123")])
def test_op_kind_drops_the_instruction_number(name, kind):
  assert profiling.op_kind(name) == kind


def test_kinds_sum_the_numbered_instructions_of_one_kind():
  ev = profiling.Event
  events = [ev("/device:GPU:0", "s", "fusion.1", 0, 10),
            ev("/device:GPU:0", "s", "fusion.2", 10, 30), ev("/device:GPU:0", "s", "gemm", 40, 5)]
  p = profiling.summarize(events, steps=1, wall_s=1e-4)
  assert [(o.name, o.ms_per_step, o.count_per_step, o.mean_us) for o in p.kinds] == [
      ("fusion", pytest.approx(0.04), 2.0, 20.0), ("gemm", pytest.approx(0.005), 1.0, 5.0)]
