"""Where a jitted step's time goes: a ``jax.profiler`` trace of a few steps, read back from its
Perfetto JSON and summarised per step.

The question it answers for a benchmark is the one wall times cannot: of a step's wall time,
how much is the compute threads doing work (kernels on an accelerator's streams, XLA thunks on
the CPU's worker threads), how many events that takes, and which of them cost the most. A
step whose compute threads are busy for most of its wall time is bound by its kernels' own
time; one that is mostly idle between events is bound by launches, the host or syncs.

Compute events: when the trace has a ``/device:...`` process, the events of its ``Stream ...``
threads (a GPU's kernels and copies; not derived lines such as ``XLA Modules``, which span
whole programs), or all its events where it has no such thread; otherwise (XLA:CPU) the events
that carry an ``hlo_op`` argument, i.e. XLA's thunks on the worker threads (not the runtime's
waits, not the Python thread's dispatch). Busy time is the union of their intervals over all
threads, so nested, overlapping or parallel events count once.

Host events: every other event of the host (``/host:...``) processes but the Python tracer's
frames (names starting with ``$``): the runtime's dispatch (``PjitFunction(...)``, the execute
calls that launch a GPU's kernels), its waits (``...::Await``) and its bookkeeping. Their
costliest names per step say where a step whose compute is mostly idle spends its wall time:
issuing work, or waiting on it. Host events nest (an execute call inside ``PjitFunction``), so
each name's time is its own span and the names' times do not add up. Only the CPU form is tested
here (no GPU in CI); the GPU form follows the thread names of XLA:GPU traces. Needs jax only
(no TensorFlow, no TensorBoard).
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import jax

@dataclasses.dataclass(frozen=True)
class Event:
  """One complete (``"ph": "X"``) trace event; times in microseconds; ``hlo_op``: the XLA
  instruction it runs, where the trace names one (else ``""``)."""
  process: str
  thread: str
  name: str
  start_us: float
  dur_us: float
  hlo_op: str = ""


@dataclasses.dataclass(frozen=True)
class OpCost:
  """The compute events of one name, per traced step."""
  name: str
  ms_per_step: float
  count_per_step: float
  mean_us: float


@dataclasses.dataclass(frozen=True)
class StepProfile:
  """A traced run of ``steps`` steps.

  ``wall_ms``: wall time per step of the traced loop (profiling overhead included);
  ``busy_ms``: the compute events' busy time per step (union of intervals); ``busy_share``:
  ``busy_ms / wall_ms``; ``events_per_step``: compute events per step; ``ops``: the costliest
  names, most expensive first; ``kinds``: the same grouped by :func:`op_kind` (XLA numbers
  every instruction, so one name is usually one instruction); ``compute``: which events
  counted (``"device"`` or ``"host"``, module docstring); ``trace``: the Perfetto trace read;
  ``host_ops``: the costliest host events by name (module docstring; empty in profiles
  written before they were recorded).
  """
  steps: int
  wall_ms: float
  busy_ms: float
  busy_share: float
  events_per_step: float
  compute: str
  ops: tuple[OpCost, ...]
  kinds: tuple[OpCost, ...]
  trace: str
  host_ops: tuple[OpCost, ...] = ()

  def to_dict(self) -> dict[str, Any]:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict[str, Any]) -> StepProfile:
    """The inverse of :meth:`to_dict` (e.g. a profile read back from a benchmark's JSON)."""
    return cls(**dict(d, ops=tuple(OpCost(**op) for op in d["ops"]),
                      kinds=tuple(OpCost(**op) for op in d["kinds"]),
                      host_ops=tuple(OpCost(**op) for op in d.get("host_ops", ()))))


def read_trace(path: str) -> list[Event]:
  """The complete events of a Perfetto/Chrome trace (``.json`` or ``.json.gz``), each with its
  process and thread names from the trace's ``process_name`` / ``thread_name`` metadata (the
  numeric id as a string where a name is missing) and its ``hlo_op`` argument."""
  opener = gzip.open if path.endswith(".gz") else open
  with opener(path, "rt") as f:
    data = json.load(f)
  raw = data["traceEvents"] if isinstance(data, dict) else data
  processes, threads = {}, {}
  for e in raw:
    if e.get("ph") == "M" and e.get("name") == "process_name":
      processes[e["pid"]] = e["args"]["name"]
    elif e.get("ph") == "M" and e.get("name") == "thread_name":
      threads[(e["pid"], e["tid"])] = e["args"]["name"]
  return [Event(processes.get(e["pid"], str(e["pid"])),
                threads.get((e["pid"], e.get("tid")), str(e.get("tid"))), e["name"],
                float(e["ts"]), float(e.get("dur", 0.0)),
                str((e.get("args") or {}).get("hlo_op", "")))
          for e in raw if e.get("ph") == "X"]


def busy_us(intervals: Iterable[tuple[float, float]]) -> float:
  """Length of the union of ``(start, duration)`` intervals (overlaps counted once)."""
  total, end = 0.0, None
  for start, dur in sorted(intervals):
    stop = start + dur
    if end is None or start > end:
      total += dur
      end = stop
    elif stop > end:
      total += stop - end
      end = stop
  return total


def op_kind(name: str) -> str:
  """``name`` without XLA's instruction numbering: ``pad_slice_fusion.77`` and
  ``loop_add_fusion_3`` -> ``pad_slice_fusion``, ``loop_add_fusion``."""
  return re.sub(r"([._]\d+)+$", "", name) or name


def costs(events: Sequence[Event], steps: int, key: Callable[[str], str], top: int
          ) -> tuple[OpCost, ...]:
  """The ``top`` costliest groups of ``events`` by ``key(name)``, per step."""
  totals, counts = collections.Counter(), collections.Counter()
  for e in events:
    totals[key(e.name)] += e.dur_us
    counts[key(e.name)] += 1
  return tuple(OpCost(name, us / 1e3 / steps, counts[name] / steps, us / counts[name])
               for name, us in totals.most_common(top))


def compute_events(events: Sequence[Event]) -> tuple[str, list[Event]]:
  """(``"device"`` or ``"host"``, the compute events): see the module docstring."""
  device = [e for e in events if e.process.startswith("/device:")]
  streams = [e for e in device if e.thread.startswith("Stream")]
  if device:
    return "device", streams or device
  return "host", [e for e in events if e.hlo_op]


def host_events(events: Sequence[Event], compute: Sequence[Event]) -> list[Event]:
  """The host events of ``events`` that are not among its ``compute`` events
  (:func:`compute_events`) or the Python tracer's frames (module docstring)."""
  counted = set(map(id, compute))
  return [e for e in events if e.process.startswith("/host:") and id(e) not in counted
          and not e.name.startswith("$")]


def summarize(events: Sequence[Event], steps: int, wall_s: float, trace: str = "",
              top: int = 12) -> StepProfile:
  """:class:`StepProfile` of ``steps`` traced steps that took ``wall_s`` seconds in all."""
  if steps < 1:
    raise ValueError(f"steps: expected >= 1, got {steps}")
  if wall_s <= 0:
    raise ValueError(f"wall_s: expected > 0, got {wall_s}")
  kind, chosen = compute_events(events)
  busy = busy_us((e.start_us, e.dur_us) for e in chosen) / 1e3 / steps
  wall_ms = 1e3 * wall_s / steps
  return StepProfile(steps, wall_ms, busy, busy / wall_ms, len(chosen) / steps, kind,
                     costs(chosen, steps, str, top), costs(chosen, steps, op_kind, top), trace,
                     costs(host_events(events, chosen), steps, str, top))


def profile_steps(step: Callable[[], Any], steps: int, log_dir: str, top: int = 12
                  ) -> StepProfile:
  """Runs ``step()`` ``steps`` times under ``jax.profiler.trace`` (each result blocked until
  ready) and summarises the trace. Warm ``step`` up (compile it) first: a compile inside the
  trace counts as a step's time. The trace is kept in a new folder under ``log_dir``."""
  if steps < 1:
    raise ValueError(f"steps: expected >= 1, got {steps}")
  os.makedirs(log_dir, exist_ok=True)
  folder = tempfile.mkdtemp(prefix="trace_", dir=log_dir)
  with jax.profiler.trace(folder, create_perfetto_trace=True):
    start = time.perf_counter()
    for _ in range(steps):
      jax.block_until_ready(step())
    wall = time.perf_counter() - start
  found = glob.glob(os.path.join(folder, "**", "perfetto_trace.json.gz"), recursive=True)
  if len(found) != 1:
    raise RuntimeError(f"expected one perfetto_trace.json.gz under {folder}, found {found}")
  return summarize(read_trace(found[0]), steps, wall, found[0], top)


def markdown(profile: StepProfile, title: str) -> str:
  """``title``, a line of totals, and tables of the costliest kinds and events, and of the
  costliest host events (nested: their times overlap)."""
  lines = [f"{title}: {profile.steps} traced steps, wall {profile.wall_ms:.2f} ms/step, "
           f"{profile.compute} compute events busy {profile.busy_ms:.2f} ms/step "
           f"({100 * profile.busy_share:.0f}% of wall), {profile.events_per_step:.0f} events "
           "per step"]
  for header, rows in (("kind", profile.kinds), ("event", profile.ops),
                       ("host event (nested spans)", profile.host_ops)):
    if not rows:
      continue
    lines += ["", f"| {header} | ms/step | count/step | mean us |", "| --- | ---: | ---: | ---: |"]
    lines += [f"| `{op.name[:90]}` | {op.ms_per_step:.3f} | {op.count_per_step:.1f} | "
              f"{op.mean_us:.1f} |" for op in rows]
  return "\n".join(lines)
