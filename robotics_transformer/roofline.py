"""A compiled step's two lower bounds: its FLOPs at the device's peak FLOP rate (the MFU's
denominator) and the bytes its kernels move at the device's peak memory bandwidth.

A step at a small fraction of both bounds is bound by neither (launches, the host, syncs:
``profiling`` says which); one near its memory bound is memory-bound however low its MFU.

- FLOPs: XLA's cost analysis of the program as lowered, before backend optimisation
  (:func:`lowered_flops`), because after compilation for a GPU convolutions are cuDNN custom
  calls that the compiled module's cost analysis leaves out. Where the backend's cost analysis
  gives no count, the lowered module's dots and convolutions are counted from its HLO text
  (:func:`matmul_flops`), as XLA counts them; there a loop or a conditional that holds neither
  counts nothing, one that does makes the count NaN unless XLA annotated the loop's trips.
- Bytes: :func:`kernel_bytes` reads the *compiled* program's HLO text and adds up, for every
  instruction that runs as its own kernel (a fusion, a custom call, a copy, an unfused
  convolution, ...), the bytes of its operands and of its result: what the kernel reads from
  and writes to memory if nothing stays in a cache between kernels, while what a fusion keeps
  in registers is not counted. It does not count a kernel's re-reads of its own inputs (a
  convolution's or a matmul's tiles), nor the workspace a custom call (cuDNN, cuBLAS) returns
  beside its result (a trailing ``u8``/``s8`` tuple element). A fusion that updates a buffer
  in place or reads a slice of one (``dynamic-update-slice``, ``dynamic-slice`` inside it, as
  in a ``scan`` that stacks its outputs) is charged the whole buffer, so there the count is an
  upper bound; the unfused instructions are charged the slice they read and write.
  Instructions that move no data (parameters, constants, tuples, bitcasts,
  ``get-tuple-element``, the ``*-done`` half of an asynchronous pair) count nothing; the
  ``*-start`` half of a copy or collective counts one read and one write of its operands; a
  ``call`` (e.g. XLA:GPU's command buffers) and an async computation count their callees'
  kernels; a ``while`` counts its body's kernels times the trip count XLA annotated
  (``known_trip_count``; the threefry loops of dropout's random bits on XLA:CPU have one) and
  its condition's once more. A ``while`` without one, or a ``conditional`` (which branch runs
  is known only at run time), makes the count NaN.
- Peaks: dense (no sparsity) figures of NVIDIA's datasheets per device-kind substring
  (:data:`PEAKS`); float32 matmuls and convolutions use TF32 tensor cores (XLA's default
  precision on Ampere and Hopper), so a float32 step is held to the TF32 peak. Unknown kinds
  (the CPU) and variants not in the table (NVL, GH200) have none; callers take an override.
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable
from typing import Any

import jax
from absl import logging


@dataclasses.dataclass(frozen=True)
class DevicePeak:
  """Dense peak throughput of one device.

  Attributes:
    bf16_tflops: bfloat16 tensor-core TFLOP/s.
    f32_tflops: float32 via TF32 tensor-core TFLOP/s.
    memory_gbps: memory (HBM) bandwidth in GB/s (10^9 bytes).
  """
  bf16_tflops: float
  f32_tflops: float
  memory_gbps: float

  def tflops(self, dtype: str) -> float:
    """The peak for a step computed in ``dtype`` ("bfloat16" or "float32")."""
    return self.bf16_tflops if dtype == "bfloat16" else self.f32_tflops


# (substring of ``jax.Device.device_kind``, peaks), the more specific first: "NVIDIA H100 PCIe"
# must not match the SXM entry ("NVIDIA H100 80GB HBM3"). NVL and Grace-Hopper parts differ
# from the SXM figures and are not listed: None, so that no wrong peak is assumed.
PEAKS: tuple[tuple[str, DevicePeak | None], ...] = (
    ("NVL", None),
    ("GH200", None),
    ("H100 PCIe", DevicePeak(756.5, 378.0, 2000.0)),
    ("H100", DevicePeak(989.4, 494.7, 3350.0)),  # SXM5, 80 GB HBM3
    ("H200", DevicePeak(989.4, 494.7, 4800.0)),  # SXM, 141 GB HBM3e
    ("A100-SXM4-80GB", DevicePeak(312.0, 156.0, 2039.0)),
    ("A100 80GB PCIe", DevicePeak(312.0, 156.0, 1935.0)),
    ("A100", DevicePeak(312.0, 156.0, 1555.0)),  # the 40 GB parts
)


def device_peak(device_kind: str) -> DevicePeak | None:
  """The :data:`PEAKS` entry whose substring ``device_kind`` contains first; None if none (or
  if that entry is None)."""
  for name, peak in PEAKS:
    if name in device_kind:
      return peak
  return None


def peaks(device_kind: str, dtype: str, tflops: float = 0.0,
          gbps: float = 0.0) -> tuple[float, float]:
  """(peak TFLOP/s for ``dtype``, peak memory GB/s) of ``device_kind`` (:func:`device_peak`);
  a non-zero ``tflops`` or ``gbps`` replaces the table's; NaN where neither is known."""
  peak = device_peak(device_kind)
  return (tflops or (peak.tflops(dtype) if peak else float("nan")),
          gbps or (peak.memory_gbps if peak else float("nan")))


def lowered_flops(lowered: Any) -> float:
  """FLOPs of one call of a lowered (not yet compiled) jitted function, by XLA's cost analysis;
  where the backend gives no count (XLA:GPU in jax 0.11), :func:`matmul_flops` of the lowered
  module: its dots and convolutions only, so a little less (the rt1 bf16 train step at batch 64,
  lowered for the CPU: 4.79 TFLOP against XLA's 5.10, which adds the elementwise ops).

  Counted before backend optimisation on purpose: an H100 run of the rt1 train step at batch
  64 reported 0.86 TFLOP compiled against 5.10 TFLOP lowered (the EfficientNet-B3's
  convolutions alone are about 3.6 GFLOP per 300 x 300 frame forward, 6 frames per window).
  """
  cost = lowered.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  flops = float((cost or {}).get("flops", float("nan")))
  if math.isnan(flops):
    return matmul_flops(lowered.as_text(dialect="hlo"))
  return flops


# Bits per element of XLA's primitive types; sub-byte arrays are packed, rounded up to bytes.
_ELEMENT_BITS = {
    "pred": 8, "s1": 1, "u1": 1, "s2": 2, "u2": 2, "s4": 4, "u4": 4, "s8": 8, "u8": 8,
    "s16": 16, "u16": 16, "s32": 32, "u32": 32, "s64": 64, "u64": 64, "f16": 16, "bf16": 16,
    "f32": 32, "f64": 64, "c64": 64, "c128": 128, "f8e4m3fn": 8, "f8e5m2": 8,
    "f8e4m3b11fnuz": 8, "f8e4m3fnuz": 8, "f8e5m2fnuz": 8, "f8e4m3": 8, "f8e3m4": 8,
    "f8e8m0fnu": 8, "f6e2m3fn": 6, "f6e3m2fn": 6, "f4e2m1fn": 4, "token": 0, "opaque": 0,
}
# An array type and its dimensions: static ("8"), bounded dynamic ("<=8") or unbounded ("?").
_ARRAY = re.compile(r"\b([a-z][a-z0-9]*)\[([0-9,<=?]*)\]")
_FREE_OPCODES = frozenset({
    "parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all",
    "add-dependency", "opt-barrier", "partition-id", "replica-id", "async-update", "domain"})
_COMMENT = re.compile(r"/\*.*?\*/")
_TRIP_COUNT = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?(?P<name>[^\s=]+)\s*=\s*(?P<rest>.*)$")
# A compiled module's computation header lists its parameters ("%f (p: f32[2]) -> f32[2] {"),
# a lowered module's does not ("closed_call.1 {").
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?(?P<name>[^\s(]+)\s*(?:\(.*)?\{\s*$")


def shape_bytes(shape: str, skip_workspace: bool = False) -> float:
  """Bytes of an HLO shape string (an array ``f32[8,32]{1,0}`` or a tuple of them);
  ``skip_workspace`` leaves out a tuple's trailing ``u8``/``s8`` element (a custom call's
  scratch)."""
  arrays = _ARRAY.findall(shape)
  if (skip_workspace and shape.startswith("(") and len(arrays) > 1
      and arrays[-1][0] in ("u8", "s8")):
    arrays = arrays[:-1]
  total = 0
  for dtype, dims in arrays:
    if dtype not in _ELEMENT_BITS:
      raise ValueError(f"HLO shape {shape!r}: unknown element type {dtype!r}")
    if "?" in dims:
      raise ValueError(f"HLO shape {shape!r}: an unbounded dynamic dimension has no size")
    # A bounded dynamic dimension ("<=8") is charged its bound, the buffer XLA allocates.
    elements = math.prod(int(d.removeprefix("<=")) for d in dims.split(",") if d)
    total += -(-_ELEMENT_BITS[dtype] * elements // 8)
  return float(total)


def _balanced(text: str, start: int) -> int:
  """Index just past the bracket group that opens at ``text[start]``."""
  depth = 0
  for i in range(start, len(text)):
    if text[i] in "({[":
      depth += 1
    elif text[i] in ")}]":
      depth -= 1
      if depth == 0:
        return i + 1
  raise ValueError(f"unbalanced HLO text: {text[start:start + 80]!r}")


def _split_top_level(text: str) -> list[str]:
  parts, depth, current = [], 0, []
  for ch in text:
    if ch in "({[":
      depth += 1
    elif ch in ")}]":
      depth -= 1
    if ch == "," and depth == 0:
      parts.append("".join(current))
      current = []
    else:
      current.append(ch)
  if "".join(current).strip():
    parts.append("".join(current))
  return parts


@dataclasses.dataclass(frozen=True)
class _Instruction:
  name: str
  shape: str
  opcode: str
  operands: tuple[str, ...]
  attributes: str


def _parse_instruction(line: str) -> _Instruction | None:
  match = _INSTRUCTION.match(line)
  if match is None:
    return None
  rest = match["rest"]
  shape_end = _balanced(rest, 0) if rest.startswith("(") else rest.index(" ")
  shape = rest[:shape_end]
  op = re.match(r"\s*([\w\-]+)\(", rest[shape_end:])
  if op is None:
    return None
  open_at = shape_end + op.end() - 1
  close_at = _balanced(rest, open_at)
  # An operand is "%name", "name" or, in some printers, "f32[2]{0} %name": its last token;
  # long operand lists carry "/*index=5*/" comments.
  listed = _COMMENT.sub("", rest[open_at + 1:close_at - 1])
  operands = tuple(part.split()[-1].lstrip("%") for part in _split_top_level(listed))
  return _Instruction(match["name"], shape, op[1], operands, rest[close_at:])


def _computations(hlo_text: str) -> tuple[dict[str, list[_Instruction]], str]:
  """Computation name -> its instructions, and the entry computation's name."""
  computations, entry, current = {}, None, None
  for line in hlo_text.splitlines():
    if current is None:
      header = _COMPUTATION.match(line)
      if header is not None:
        current = header["name"]
        computations[current] = []
        if line.startswith("ENTRY"):
          entry = current
    elif line.startswith("}"):  # "}" or, on another thread, '}, execution_thread="..."'
      current = None
    else:
      instruction = _parse_instruction(line)
      if instruction is not None:
        computations[current].append(instruction)
  if entry is None:
    raise ValueError("HLO text without an ENTRY computation")
  return computations, entry


def _walk(hlo_text: str, cost: Callable[[_Instruction, dict[str, str]], float]) -> float:
  """Sum of ``cost(instruction, shapes of its computation)`` over the instructions a call of the
  module's entry runs: a ``call`` or ``async-start`` counts its callee, a ``while`` its body
  times XLA's annotated trip count and its condition once more (NaN without one, unless
  neither costs anything), a ``conditional`` makes the sum NaN unless none of its branches
  costs anything (which branch runs is known only at run time)."""
  computations, entry = _computations(hlo_text)

  def total(name: str) -> float:
    shapes = {i.name: i.shape for i in computations[name]}
    count = 0.0
    for ins in computations[name]:
      if ins.opcode == "conditional":
        listed = re.search(r"\bbranch_computations=\{([^}]*)\}", ins.attributes)
        branches = ([b.strip().lstrip("%") for b in listed[1].split(",")] if listed else
                    re.findall(r"\b(?:true|false)_computation=%?([^\s,}]+)", ins.attributes))
        if not branches or any(total(b) != 0 for b in branches):
          return float("nan")  # which branch runs is known only at run time
        continue
      if ins.opcode == "while":
        body, condition = (re.search(rf"\b{key}=%?([^\s,}}]+)", ins.attributes)[1]
                           for key in ("body", "condition"))
        per_trip, test = total(body), total(condition)
        trips = _TRIP_COUNT.search(ins.attributes)
        if trips is not None:
          count += int(trips[1]) * per_trip + (int(trips[1]) + 1) * test
        elif per_trip != 0 or test != 0:  # a loop that costs nothing needs no trip count
          return float("nan")
        continue
      callee = re.search(r"\b(?:to_apply|calls)=%?([^\s,}]+)", ins.attributes)
      if ins.opcode in ("call", "async-start") and callee is not None:
        count += total(callee[1])
        continue
      count += cost(ins, shapes)
    return count

  return total(entry)


def _instruction_bytes(ins: _Instruction, shapes: dict[str, str]) -> float:
  """What one kernel reads and writes (:func:`kernel_bytes`)."""
  if ins.opcode in _FREE_OPCODES or ins.opcode.endswith("-done"):
    return 0.0
  operand_bytes = [shape_bytes(shapes[o]) if o in shapes else 0.0 for o in ins.operands]
  if ins.opcode.endswith("-start"):  # copy-start, all-reduce-start, ...
    return 2 * sum(operand_bytes)
  if ins.opcode == "dynamic-update-slice":  # in place: the update read, then written
    return 2 * operand_bytes[1] + sum(operand_bytes[2:])
  if ins.opcode == "dynamic-slice":  # the slice read, then written
    return 2 * shape_bytes(ins.shape) + sum(operand_bytes[1:])
  return (shape_bytes(ins.shape, skip_workspace=ins.opcode == "custom-call")
          + sum(operand_bytes))


def kernel_bytes(hlo_text: str) -> float:
  """Bytes read and written by the kernels of a compiled HLO module (module docstring); NaN
  where control flow makes it unknown.

  Args:
    hlo_text: ``compiled.as_text()`` of a jitted function.
  """
  return _walk(hlo_text, _instruction_bytes)


def _dims(shape: str) -> list[int]:
  """The dimensions of an HLO array shape (``f32[8,32]{1,0}`` -> [8, 32])."""
  arrays = _ARRAY.findall(shape)
  if len(arrays) != 1:
    raise ValueError(f"expected one array shape, got {shape!r}")
  return [int(d.removeprefix("<=")) for d in arrays[0][1].split(",") if d]


def _attribute(attributes: str, key: str) -> str | None:
  match = re.search(rf"\b{key}=(\{{[^}}]*\}}|[^\s,]+)", attributes)
  return match[1].strip("{}") if match else None


def _valid_taps(size_in: int, size_out: int, kernel: int, stride: int, pad_low: int,
                lhs_dilation: int, rhs_dilation: int) -> int:
  """(output position, kernel tap) pairs of one spatial dimension whose input position is a
  real element: not padding, not a hole of a dilated input."""
  span = (size_in - 1) * lhs_dilation
  count = 0
  for o in range(size_out):
    for k in range(kernel):
      position = o * stride + k * rhs_dilation - pad_low
      count += 0 <= position <= span and position % lhs_dilation == 0
  return count


def _convolution_flops(ins: _Instruction, shapes: dict[str, str]) -> float:
  lhs_labels, rest = _attribute(ins.attributes, "dim_labels").split("_")
  rhs_labels, out_labels = rest.split("->")
  lhs, rhs, out = _dims(shapes[ins.operands[0]]), _dims(shapes[ins.operands[1]]), _dims(ins.shape)
  window = dict(item.split("=") for item in (_attribute(ins.attributes, "window") or "").split())
  # The window lists spatial dimension 0, 1, ... in that order, whatever the operands' layout.
  spatial = sorted(c for c in lhs_labels if c.isdigit())

  def per_dim(key: str, default: str) -> list[str]:
    return window.get(key, "x".join([default] * len(spatial))).split("x")

  strides, pads = per_dim("stride", "1"), per_dim("pad", "0_0")
  lhs_dilation, rhs_dilation = per_dim("lhs_dilate", "1"), per_dim("rhs_dilate", "1")
  taps = 1
  for i, d in enumerate(spatial):
    taps *= _valid_taps(lhs[lhs_labels.index(d)], out[out_labels.index(d)],
                        rhs[rhs_labels.index(d)], int(strides[i]), int(pads[i].split("_")[0]),
                        int(lhs_dilation[i]), int(rhs_dilation[i]))
  groups = int(_attribute(ins.attributes, "feature_group_count") or 1)
  features_per_group = lhs[lhs_labels.index("f")] // groups
  return 2.0 * out[out_labels.index("b")] * out[out_labels.index("f")] * taps * features_per_group


def _instruction_flops(ins: _Instruction, shapes: dict[str, str]) -> float:
  """Two FLOPs per multiply-add of a ``dot`` or ``convolution``; nothing for other ops."""
  if ins.opcode == "dot":
    contracting = _attribute(ins.attributes, "lhs_contracting_dims") or ""
    lhs = _dims(shapes[ins.operands[0]])
    depth = math.prod(lhs[int(d)] for d in contracting.split(",") if d)
    return 2.0 * math.prod(_dims(ins.shape)) * depth
  if ins.opcode == "convolution":
    return _convolution_flops(ins, shapes)
  return 0.0


def matmul_flops(hlo_text: str) -> float:
  """FLOPs of the dots and convolutions of an HLO module, two per multiply-add, counted as
  XLA's cost analysis counts them: a convolution is charged only the kernel taps that meet a
  real input element (not padding, not the holes of a dilated input), and a grouped one only
  its group's input features. Other instructions count nothing. NaN where control flow makes
  it unknown (:func:`kernel_bytes`' rules).

  Args:
    hlo_text: ``lowered.as_text(dialect="hlo")`` (before backend optimisation, whose GPU
      convolutions are custom calls this does not count).
  """
  return _walk(hlo_text, _instruction_flops)


def compiled_bytes(compiled: Any) -> float:
  """:func:`kernel_bytes` of a ``jax.stages.Compiled``; NaN, with a warning, for an HLO form the
  count does not know (an element type added to a later XLA, an unbounded dimension), so that
  a benchmark reports no bandwidth figure rather than stopping."""
  try:
    return kernel_bytes(compiled.as_text())
  except ValueError as e:
    logging.warning("no byte count for this program: %s", e)
    return float("nan")


@dataclasses.dataclass(frozen=True)
class Roofline:
  """One step against its two bounds.

  Attributes:
    step_s: measured step time (seconds).
    flops: FLOPs per step (:func:`lowered_flops`).
    bytes_moved: bytes per step (:func:`kernel_bytes`).
    peak_tflops: the device's peak for the step's dtype (NaN if unknown).
    peak_gbps: the device's memory bandwidth in GB/s (NaN if unknown).
  """
  step_s: float
  flops: float
  bytes_moved: float
  peak_tflops: float
  peak_gbps: float

  @property
  def compute_bound_s(self) -> float:
    """The step's FLOPs at the peak FLOP rate."""
    return self.flops / (self.peak_tflops * 1e12)

  @property
  def memory_bound_s(self) -> float:
    """The step's bytes at the peak memory bandwidth."""
    return self.bytes_moved / (self.peak_gbps * 1e9)

  @property
  def mfu(self) -> float:
    """Model FLOPs utilisation: compute bound / step time."""
    return self.compute_bound_s / self.step_s

  @property
  def bandwidth_use(self) -> float:
    """Share of the peak bandwidth the step's bytes take: memory bound / step time."""
    return self.memory_bound_s / self.step_s


def of_jitted(fn: Any, args: tuple, step_s: float, dtype: str, tflops: float = 0.0,
              gbps: float = 0.0) -> Roofline:
  """The bounds of the jitted ``fn`` called on ``args`` (lowered and compiled once more here,
  on the default device) against its measured ``step_s``; ``tflops``/``gbps`` as in
  :func:`peaks`."""
  lowered = fn.lower(*args)
  peak_tflops, peak_gbps = peaks(jax.devices()[0].device_kind, dtype, tflops, gbps)
  return Roofline(step_s, lowered_flops(lowered), compiled_bytes(lowered.compile()),
                  peak_tflops, peak_gbps)
