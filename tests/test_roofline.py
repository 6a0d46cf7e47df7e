"""robotics_transformer.roofline: FLOPs against closed forms (2 per multiply-add), kernel bytes
against hand counts of HLO modules, the peaks against NVIDIA's datasheet figures."""

import jax
import jax.numpy as jnp
import pytest

from robotics_transformer import roofline


def test_lowered_flops_of_a_matmul_is_two_m_n_k():
  m, k, n = 24, 40, 56
  lowered = jax.jit(jnp.matmul).lower(jnp.ones((m, k)), jnp.ones((k, n)))
  assert roofline.lowered_flops(lowered) == pytest.approx(2 * m * n * k, rel=1e-6)


def test_lowered_flops_counts_a_convolution():
  batch, height, width, c_in, c_out, kernel = 2, 12, 10, 3, 8, 3

  def conv(x, w):
    return jax.lax.conv_general_dilated(x, w, (1, 1), "VALID",
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"))

  lowered = jax.jit(conv).lower(jnp.ones((batch, height, width, c_in)),
                                jnp.ones((kernel, kernel, c_in, c_out)))
  out_positions = batch * (height - kernel + 1) * (width - kernel + 1)
  expected = 2 * out_positions * c_out * c_in * kernel * kernel
  # XLA may add the output's element count (the accumulations' adds); allow for that only.
  assert expected <= roofline.lowered_flops(lowered) <= expected + out_positions * c_out



def _xla_flops(lowered):
  cost = lowered.cost_analysis()
  return (cost[0] if isinstance(cost, (list, tuple)) else cost)["flops"]


CONVOLUTIONS = [  # (stride, padding, lhs dilation, rhs dilation, feature groups)
    ((1, 1), "VALID", (1, 1), (1, 1), 1),
    ((2, 2), ((0, 1), (0, 1)), (1, 1), (1, 1), 1),       # the keras stride-2 padding
    ((2, 1), ((1, 2), (2, 0)), (1, 1), (2, 1), 1),       # asymmetric, dilated kernel
    ((1, 1), ((2, 2), (1, 1)), (2, 2), (1, 1), 1),       # dilated input (a transposed conv)
    ((2, 2), "SAME", (1, 1), (1, 1), 6),                 # depthwise
    ((1, 1), ((1, 1), (1, 1)), (1, 1), (1, 1), 2),       # two groups
]


@pytest.mark.parametrize("stride, padding, lhs_dilation, rhs_dilation, groups", CONVOLUTIONS)
def test_matmul_flops_of_convolutions_and_their_gradients_equal_xlas_count(
    stride, padding, lhs_dilation, rhs_dilation, groups):
  """Independent reference: XLA:CPU's cost analysis of the same lowered module, which charges
  a convolution only the taps that meet real input elements. The functions hold convolutions
  alone (the gradients are a vjp with a given cotangent), so the counts must be equal."""
  x = jnp.ones((2, 11, 9, 6))
  w = jnp.ones((3, 2, 6 // groups, 12))

  def conv(x, w):
    return jax.lax.conv_general_dilated(x, w, stride, padding, lhs_dilation, rhs_dilation,
                                        ("NHWC", "HWIO", "NHWC"), feature_group_count=groups)

  y = jax.eval_shape(conv, x, w)
  gradients = lambda x, w, g: jax.vjp(conv, x, w)[1](g)
  for fn, args in ((conv, (x, w)), (gradients, (x, w, jnp.ones(y.shape, y.dtype)))):
    lowered = jax.jit(fn).lower(*args)
    text = lowered.as_text(dialect="hlo")
    assert text.count(" convolution(") == (1 if fn is conv else 2)
    assert roofline.matmul_flops(text) == _xla_flops(lowered)


@pytest.mark.parametrize("layouts, stride, padding", [
    (("NWHC", "HWIO", "NHWC"), (2, 1), ((1, 1), (0, 0))),
    (("NHWC", "WHIO", "NWHC"), (3, 1), ((0, 0), (2, 2))),
    (("NCHW", "OIHW", "NCHW"), (1, 2), ((2, 0), (1, 1)))])
def test_matmul_flops_reads_the_window_by_spatial_dimension_in_any_layout(layouts, stride,
                                                                         padding):
  conv = lambda x, w: jax.lax.conv_general_dilated(x, w, stride, padding,
                                                   dimension_numbers=layouts)
  x = jnp.ones((2, 9, 8, 3) if layouts[0] != "NCHW" else (2, 3, 9, 8))
  w = jnp.ones({"HWIO": (3, 1, 3, 4), "WHIO": (1, 3, 3, 4), "OIHW": (4, 3, 3, 1)}[layouts[1]])
  y = jax.eval_shape(conv, x, w)
  gradients = lambda x, w, g: jax.vjp(conv, x, w)[1](g)
  for fn, args in ((conv, (x, w)), (gradients, (x, w, jnp.ones(y.shape, y.dtype)))):
    lowered = jax.jit(fn).lower(*args)
    assert roofline.matmul_flops(lowered.as_text(dialect="hlo")) == _xla_flops(lowered)


def test_matmul_flops_of_a_conditional_is_nan_only_if_a_branch_has_a_dot():
  a = jnp.ones((4, 4))
  no_dots = lambda p, a: jax.lax.cond(p, lambda a: a * 2, lambda a: a + 1, a) @ a
  lowered = jax.jit(no_dots).lower(True, a)
  assert " conditional(" in lowered.as_text(dialect="hlo")
  assert roofline.matmul_flops(lowered.as_text(dialect="hlo")) == 2 * 4 * 4 * 4
  with_dot = lambda p, a: jax.lax.cond(p, lambda a: a @ a, lambda a: a, a)
  flops = roofline.matmul_flops(jax.jit(with_dot).lower(True, a).as_text(dialect="hlo"))
  assert flops != flops


def test_matmul_flops_of_a_batched_dot_and_a_grouped_convolution_by_hand():
  a, b = jnp.ones((3, 5, 6)), jnp.ones((3, 6, 7))
  lowered = jax.jit(lambda a, b: jnp.einsum("bij,bjk->bik", a, b)).lower(a, b)
  assert roofline.matmul_flops(lowered.as_text(dialect="hlo")) == 2 * 3 * 5 * 7 * 6
  # A 3 x 3 depthwise convolution, VALID, stride 1: every output element is 9 multiply-adds.
  depthwise = lambda x, w: jax.lax.conv_general_dilated(
      x, w, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC"), feature_group_count=4)
  lowered = jax.jit(depthwise).lower(jnp.ones((2, 8, 7, 4)), jnp.ones((3, 3, 1, 4)))
  assert roofline.matmul_flops(lowered.as_text(dialect="hlo")) == 2 * (2 * 6 * 5 * 4) * 9


def test_matmul_flops_counts_a_loop_only_when_its_trips_are_known():
  # A lowered module's loops carry no trip count: one with a dot in it is unknown (NaN),
  # one without a dot or convolution costs nothing whatever its trips.
  with_dot = jax.jit(lambda a, b: jax.lax.fori_loop(0, 3, lambda i, c: c @ b, a)).lower(
      jnp.ones((5, 5)), jnp.ones((5, 5)))
  flops = roofline.matmul_flops(with_dot.as_text(dialect="hlo"))
  assert flops != flops
  elementwise_loop = lambda a, b: jax.lax.fori_loop(0, 3, lambda i, c: c * 2, a) @ b
  lowered = jax.jit(elementwise_loop).lower(jnp.ones((5, 5)), jnp.ones((5, 5)))
  assert roofline.matmul_flops(lowered.as_text(dialect="hlo")) == 2 * 5 * 5 * 5
  # With XLA's annotation (a compiled module's) the body counts once per trip.
  assert roofline.matmul_flops(DOT_LOOP) == 4 * 2 * 8 * 8 * 8


DOT_LOOP = """HloModule m

%body (p: (s32[], f32[8,8])) -> (s32[], f32[8,8]) {
  %p = (s32[], f32[8,8]{1,0}) parameter(0)
  %i = s32[] get-tuple-element(%p), index=0
  %m = f32[8,8]{1,0} get-tuple-element(%p), index=1
  %d = f32[8,8]{1,0} dot(%m, %m), lhs_contracting_dims={1}, rhs_contracting_dims={0}
  ROOT %t = (s32[], f32[8,8]{1,0}) tuple(%i, %d)
}

%cond (p: (s32[], f32[8,8])) -> pred[] {
  %p = (s32[], f32[8,8]{1,0}) parameter(0)
  %i = s32[] get-tuple-element(%p), index=0
  %n = s32[] constant(4)
  ROOT %lt = pred[] compare(%i, %n), direction=LT
}

ENTRY %main (x: f32[8,8]) -> (s32[], f32[8,8]) {
  %x = f32[8,8]{1,0} parameter(0)
  %zero = s32[] constant(0)
  %init = (s32[], f32[8,8]{1,0}) tuple(%zero, %x)
  ROOT %loop = (s32[], f32[8,8]{1,0}) while(%init), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"4"}}
}
"""


def test_lowered_flops_falls_back_to_the_dots_and_convolutions_without_a_cost_analysis():
  class NoCount:  # what jax 0.11's XLA:GPU lowering returned: no "flops" key
    def __init__(self, lowered):
      self.lowered = lowered

    def cost_analysis(self):
      return {}

    def as_text(self, dialect):
      return self.lowered.as_text(dialect=dialect)

  lowered = jax.jit(jnp.matmul).lower(jnp.ones((4, 3)), jnp.ones((3, 2)))
  assert roofline.lowered_flops(NoCount(lowered)) == 2 * 4 * 2 * 3

# A module in the shape XLA:GPU prints one: a command buffer called from the entry, a cuDNN
# custom call with its u8 workspace, data-free bitcasts, tuples and get-tuple-elements, one
# operand printed with its shape and one after an index comment.
MODULE = """HloModule m, entry_computation_layout={(f32[4,8]{1,0}, bf16[16]{0})->(f32[4,8]{1,0}, f32[])}

%add (l: f32[], r: f32[]) -> f32[] {
  %l = f32[] parameter(0)
  %r = f32[] parameter(1)
  ROOT %s = f32[] add(%l, %r)
}

%fused (p0: f32[4,8]) -> f32[4,8] {
  %p0 = f32[4,8]{1,0} parameter(0)
  ROOT %neg = f32[4,8]{1,0} negate(%p0)
}

%command_buffer (a: f32[4,8], b: bf16[16]) -> f32[4,8] {
  %a = f32[4,8]{1,0} parameter(0)
  %b = bf16[16]{0} parameter(1)
  %f = f32[4,8]{1,0} fusion(f32[4,8]{1,0} %a), kind=kLoop, calls=%fused, metadata={op_name="jit(f)/neg"}
  %conv = (f32[4,8]{1,0}, u8[1024]{0}) custom-call(%f, /*index=1*/%b), custom_call_target="__cudnn$convForward"
  ROOT %gte = f32[4,8]{1,0} get-tuple-element(%conv), index=0
}

ENTRY %main (x: f32[4,8], y: bf16[16]) -> (f32[4,8], f32[]) {
  %x = f32[4,8]{1,0} parameter(0)
  %y = bf16[16]{0} parameter(1)
  %c = f32[] constant(0)
  %cb = f32[4,8]{1,0} call(%x, %y), to_apply=%command_buffer
  %bc = f32[32]{0} bitcast(%cb)
  %sum = f32[] reduce(%bc, %c), dimensions={0}, to_apply=%add
  ROOT %t = (f32[4,8]{1,0}, f32[]) tuple(%cb, %sum)
}
"""


def test_kernel_bytes_adds_each_kernels_operands_and_result():
  fusion = 4 * 32 + 4 * 32            # reads a, writes f
  custom_call = 4 * 32 + 4 * 32 + 2 * 16  # writes its result (not the workspace), reads f and b
  reduce = 4 + 4 * 32 + 4             # writes the sum, reads bc and the constant
  assert roofline.kernel_bytes(MODULE) == fusion + custom_call + reduce


def test_kernel_bytes_of_a_compiled_elementwise_step_is_one_read_and_one_write():
  compiled = jax.jit(lambda x: x * 2 + 1).lower(jnp.zeros(1000, jnp.float32)).compile()
  assert roofline.compiled_bytes(compiled) == 2 * 4 * 1000


LOOP = """HloModule loop

%body (s: (s32[], f32[100])) -> (s32[], f32[100]) {
  %s = (s32[], f32[100]{0}) parameter(0)
  %i = s32[] get-tuple-element(%s), index=0
  %y = f32[100]{0} get-tuple-element(%s), index=1
  %one = s32[] constant(1)
  %next = s32[] add(%i, %one)
  %double = f32[100]{0} fusion(%y), kind=kLoop, calls=%double_computation
  ROOT %out = (s32[], f32[100]{0}) tuple(%next, %double)
}

%cond (s: (s32[], f32[100])) -> pred[] {
  %s = (s32[], f32[100]{0}) parameter(0)
  %i = s32[] get-tuple-element(%s), index=0
  %n = s32[] constant(7)
  ROOT %lt = pred[] compare(%i, %n), direction=LT
}

ENTRY %main (x: f32[100]) -> f32[100] {
  %x = f32[100]{0} parameter(0)
  %zero = s32[] constant(0)
  %init = (s32[], f32[100]{0}) tuple(%zero, %x)
  %loop = (s32[], f32[100]{0}) while(%init), condition=%cond, body=%body, backend_config={"known_induction_variable":{"tuple_index":"0"},"known_trip_count":{"n":"7"}}
  ROOT %r = f32[100]{0} get-tuple-element(%loop), index=1
}
"""


def test_kernel_bytes_of_a_loop_is_its_trip_count_times_its_body_and_condition():
  body = (4 + 4 + 4) + (400 + 400)  # the counter's add, the fusion
  condition = 4 + 4 + 1             # compare: two s32 in, one pred out
  # The condition runs once more than the body: the test that ends the loop.
  assert roofline.kernel_bytes(LOOP) == 7 * body + 8 * condition
  # Without XLA's trip-count annotation, or with a branch chosen at run time: unknown.
  unknown = LOOP.replace(',"known_trip_count":{"n":"7"}', "")
  assert roofline.kernel_bytes(unknown) != roofline.kernel_bytes(unknown)  # NaN
  branch = MODULE.replace("call(%x, %y), to_apply=%command_buffer",
                          "conditional(%x, %y), branch_computations={%command_buffer}")
  assert roofline.kernel_bytes(branch) != roofline.kernel_bytes(branch)


def test_kernel_bytes_of_a_compiled_loop_counts_every_trip():
  loop = lambda x: jax.lax.fori_loop(0, 3, lambda i, y: y * 2, x)
  compiled = jax.jit(loop).lower(jnp.zeros(1000, jnp.float32)).compile()
  # Three trips that each read and write the 4,000-byte carry, and at most one copy of it in
  # and out around the loop plus the counter's few bytes.
  assert 3 * 8000 <= roofline.compiled_bytes(compiled) <= 5 * 8000 + 200


ASYNC_AND_IN_PLACE = """HloModule m

%host_side (p: f32[1000]) -> f32[1000] {
  %p = f32[1000]{0} parameter(0)
  ROOT %n = f32[1000]{0} negate(%p)
}, execution_thread="host"

ENTRY %main (x: f32[1000], buf: f32[50,1000], upd: f32[1,1000], i: s32[]) -> f32[50,1000] {
  %x = f32[1000]{0} parameter(0)
  %buf = f32[50,1000]{1,0} parameter(1)
  %upd = f32[1,1000]{1,0} parameter(2)
  %i = s32[] parameter(3)
  %z = s32[] constant(0)
  %cs = (f32[1000]{0}, f32[1000]{0}, u32[]) copy-start(%x)
  %cd = f32[1000]{0} copy-done(%cs)
  %ars = f32[1000]{0} all-reduce-start(%cd), to_apply=%host_side
  %ard = f32[1000]{0} all-reduce-done(%ars)
  %row = f32[1,1000]{1,0} dynamic-slice(%buf, %i, %z), dynamic_slice_sizes={1,1000}
  ROOT %out = f32[50,1000]{1,0} dynamic-update-slice(%buf, %upd, %i, %z)
}
"""


def test_asynchronous_pairs_and_slices_are_charged_what_they_move():
  copy = 2 * 4000            # copy-start reads x and writes its copy; copy-done moves nothing
  all_reduce = 2 * 4000      # likewise for the collective
  dynamic_slice = 2 * 4000 + 4 + 4   # one 1,000-float row read and written, and its indices
  in_place = 2 * 4000 + 4 + 4        # the update read and written into the buffer in place
  # The computation that closes with '}, execution_thread="host"' ends there: ENTRY is found.
  assert roofline.kernel_bytes(ASYNC_AND_IN_PLACE) == (copy + all_reduce + dynamic_slice
                                                       + in_place)


def test_shape_bytes_and_unknown_types():
  assert roofline.shape_bytes("bf16[2,3]{1,0}") == 12
  assert roofline.shape_bytes("(f32[2]{0}, pred[5]{0}, s4[4]{0})") == 8 + 5 + 2
  assert roofline.shape_bytes("s4[3]{0}") == 2          # 12 bits, packed, rounded up
  assert roofline.shape_bytes("f32[<=4,8]{1,0}") == 128  # a bounded dimension: its bound
  with pytest.raises(ValueError, match="unbounded dynamic dimension"):
    roofline.shape_bytes("f32[?]{0}")
  assert roofline.shape_bytes("(f32[2]{0}, u8[64]{0})", skip_workspace=True) == 8
  assert roofline.shape_bytes("u8[64]{0}", skip_workspace=True) == 64  # an array is its data
  with pytest.raises(ValueError, match="unknown element type 'q7'"):
    roofline.shape_bytes("q7[2]")


@pytest.mark.parametrize("kind, bf16, f32, gbps", [
    ("NVIDIA H100 80GB HBM3", 989.4, 494.7, 3350.0),  # SXM5
    ("NVIDIA H100 PCIe", 756.5, 378.0, 2000.0),
    ("NVIDIA H200", 989.4, 494.7, 4800.0),
    ("NVIDIA A100-SXM4-80GB", 312.0, 156.0, 2039.0),
    ("NVIDIA A100-SXM4-40GB", 312.0, 156.0, 1555.0),
    ("NVIDIA A100 80GB PCIe", 312.0, 156.0, 1935.0),
    ("NVIDIA A100-PCIE-40GB", 312.0, 156.0, 1555.0),
])
def test_device_peaks_are_the_datasheets_dense_figures(kind, bf16, f32, gbps):
  peak = roofline.device_peak(kind)
  assert (peak.tflops("bfloat16"), peak.tflops("float32"), peak.memory_gbps) == (bf16, f32,
                                                                                  gbps)


def test_a_cpu_and_unlisted_variants_have_no_peak():
  # The NVL and Grace-Hopper parts would otherwise take the SXM figures by substring.
  for kind in ("cpu", "NVIDIA H100 NVL", "NVIDIA H200 NVL", "NVIDIA GH200 480GB"):
    assert roofline.device_peak(kind) is None, kind


def test_roofline_bounds():
  # 100 TFLOP at 500 TFLOP/s: 0.2 s; 1.5 TB at 3,000 GB/s: 0.5 s; a 1 s step uses 20% and 50%.
  r = roofline.Roofline(step_s=1.0, flops=100e12, bytes_moved=1.5e12, peak_tflops=500.0,
                        peak_gbps=3000.0)
  assert (r.compute_bound_s, r.memory_bound_s) == pytest.approx((0.2, 0.5))
  assert (r.mfu, r.bandwidth_use) == pytest.approx((0.2, 0.5))


def test_peaks_take_the_table_or_the_overrides():
  assert roofline.peaks("NVIDIA H200", "bfloat16") == (989.4, 4800.0)
  assert roofline.peaks("NVIDIA H200", "float32", gbps=4000.0) == (494.7, 4000.0)
  tflops, gbps = roofline.peaks("cpu", "float32")
  assert tflops != tflops and gbps != gbps  # NaN: nothing known, nothing assumed
  assert roofline.peaks("cpu", "float32", 1.0, 2.0) == (1.0, 2.0)


def test_of_jitted_bounds_an_elementwise_step():
  fn = jax.jit(lambda x: x * 2 + 1)
  bounds = roofline.of_jitted(fn, (jnp.zeros(1000, jnp.float32),), step_s=1e-3,
                              dtype="float32", tflops=1.0, gbps=16.0)
  # A multiply and an add per element; one read and one write of 4,000 bytes.
  assert (bounds.flops, bounds.bytes_moved) == (2000, 8000)
  assert bounds.memory_bound_s == pytest.approx(8000 / 16e9)
  assert bounds.bandwidth_use == pytest.approx(8000 / 16e9 / 1e-3)


def test_compiled_bytes_of_an_unknown_hlo_form_is_nan_not_an_error():
  # A benchmark run on a newer XLA keeps its other figures where the count meets a new type.
  module = MODULE.replace("bf16[16]{0} parameter(1)", "q7[16]{0} parameter(1)")
  with pytest.raises(ValueError, match="unknown element type 'q7'"):
    roofline.kernel_bytes(module)
  compiled = type("Compiled", (), {"as_text": lambda self: module})()
  assert roofline.compiled_bytes(compiled) != roofline.compiled_bytes(compiled)  # NaN
