"""RT-1 policy latency on an accelerator: the cached one-pass policy against (a) re-encoding
the whole window every step and (b) the original's 11 sequential transformer passes; plus,
with ``--sim``, the evaluation loop's control steps/s (policy + physics + render), one row per
``--dtypes`` value and one with a random policy.

::

    python benchmarks/policy_latency.py --out=/tmp/policy_latency.md
    python benchmarks/policy_latency.py --sim --out=/tmp/policy_latency.md

Per (dtype, batch norm, command buffers, mode, batch): p50 / p90 of the per-step wall time
(each step ends with ``block_until_ready``; warm-up steps first, the state carried from step to
step) and the throughput batch / p50. Before timing, the timed modes' actions are checked equal
to the cached policy's on a short episode (the table says whether they were).

Three inference levers of issue 20 are axes: ``--batch_norm=unfolded,folded`` (the
EfficientNet's BatchNorms folded into its convolutions, ``SequencePolicy(fold_batch_norm=True)``;
the table gives the share of the episode's action tokens equal to the unfolded policy's),
``--command_buffers=defaults,off,all`` (XLA's CUDA-graph settings,
``compile_options.command_buffer_options``; GPU only, XLA:CPU ignores them) and
``--parameter_cast=in_step,once`` (a bfloat16 policy's parameters cast inside every step, as
``step`` runs them, or once before the steps: ``SequencePolicy.cast_variables``, the same
bits)::

    python benchmarks/policy_latency.py --dtypes=bfloat16 --batch_sizes=1,256 --modes=cached \\
        --batch_norm=unfolded,folded --command_buffers=defaults,off,all --out=/tmp/levers.md

``--profile_steps=N`` then traces N more steps of every cell with ``jax.profiler``
(``robotics_transformer.profiling``) and appends, per cell, how much of the step's wall time the
device (or, on the CPU, XLA's thunks) was busy, its events per step and the costliest ones: a
step busy for most of its wall time is bound by its kernels, one mostly idle by launches or the
host. The traces stay under ``--profile_dir`` (Perfetto JSON)::

    python benchmarks/policy_latency.py --dtypes=bfloat16 --batch_sizes=1 --modes=cached \\
        --profile_steps=20 --profile_dir=/tmp/traces --out=/tmp/profile.md

``--roofline`` compiles every cell once more, ahead of time, to count its FLOPs and the bytes its
kernels read and write (``robotics_transformer.roofline``), and appends each cell's MFU and
memory-bandwidth bound: the time its bytes take at the device's peak bandwidth and that bound's
share of the p50 step (peaks by device kind, or ``--peak_tflops`` / ``--peak_gbps``)::

    python benchmarks/policy_latency.py --dtypes=bfloat16 --batch_sizes=1,256 --modes=cached \\
        --roofline --out=/tmp/policy_roofline.md

Needs jax, flax, numpy and ml_collections; the ``--sim`` part also mujoco/mjx/warp, tqdm and
imageio. Random weights (latency does not depend on their values).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import sys
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from robotics_transformer import cli, configs, models, profiling, roofline, specs
from robotics_transformer.sequence_agent import compile_options
from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy, random_observation

MODES = ("cached", "rewindow", "sequential")
BATCH_NORMS = ("unfolded", "folded")
# "in_step": the parameters as stored (float32), cast inside every step (what ``step`` runs);
# "once": ``SequencePolicy.cast_variables``, the casts done once. A float32 policy has none: "-".
PARAMETER_CASTS = ("in_step", "once")


def make_steppers(policy: SequencePolicy, xla_options: dict[str, str] | None = None
                  ) -> dict[str, Callable]:
  """mode -> jitted ``(variables, carry, observation) -> (tokens, carry)``, compiled with
  ``xla_options`` (``compiler_options`` of ``jax.jit``)."""
  net = policy.network
  t_len = net.time_sequence_length

  def cached(variables, state, obs):
    _, state, aux = policy.apply(variables, state, obs)
    return aux["action_tokens"], state

  def rewindow(variables, window, obs):
    # The window of raw frames is the carry; every step re-encodes all T frames.
    images = jnp.concatenate([window["image"][:, 1:], obs["image"][:, None]], axis=1)
    context = jnp.concatenate([window["natural_language_embedding"][:, 1:],
                               obs["natural_language_embedding"][:, None]], axis=1)
    window = {"image": images, "natural_language_embedding": context}
    actions = models.dummy_actions(net, images.shape[0], t_len)
    out = net.apply(variables, window, actions)
    return out["predicted_tokens"][:, -1], window

  def sequential(variables, state, obs):
    # The original's decoding: one transformer pass per action token (decode_per_token).
    _, state, aux = net.apply(variables, obs, state, per_token=True, method="infer_step")
    return aux["action_tokens"], state

  return {name: jax.jit(fn, compiler_options=xla_options or None)
          for name, fn in (("cached", cached), ("rewindow", rewindow),
                           ("sequential", sequential))}


def initial_carry(policy: SequencePolicy, mode: str, batch: int):
  if mode == "rewindow":  # a window of T zero frames
    return models.dummy_observations(policy.config.model, batch)
  return policy.initial_state(batch)


def episode_tokens(policy: SequencePolicy, steppers, steps: int, modes
                   ) -> dict[str, np.ndarray]:
  """mode -> its action tokens [steps - T + 1, 1, A] on one random episode of ``steps`` frames,
  for "cached" and ``modes`` (batch 1, so the batch-1 timing reuses the compiled programs).

  ``rewindow`` starts from a window of zero frames, so it matches the cache only once the
  window holds ``T`` real frames: the tokens start at step ``T - 1``.
  """
  outs = {}
  for mode in ["cached"] + [m for m in modes if m != "cached"]:
    fn = steppers[mode]
    carry = initial_carry(policy, mode, 1)
    seq = []
    for i in range(steps):
      tokens, carry = fn(policy.variables, carry, random_observation(policy, 1, seed=i))
      seq.append(np.asarray(tokens))
    outs[mode] = np.stack(seq)[policy.time_sequence_length - 1:]
  return outs


def time_mode(fn, variables, carry, obs, warmup: int, iters: int, budget_s: float):
  """Per-step wall times (s): ``warmup`` untimed steps, then up to ``iters`` timed ones
  (stopping early after ``budget_s`` once 5 are done)."""
  for _ in range(warmup):
    tokens, carry = fn(variables, carry, obs)
  jax.block_until_ready((tokens, carry))
  times, start = [], time.perf_counter()
  for _ in range(iters):
    t0 = time.perf_counter()
    tokens, carry = fn(variables, carry, obs)
    jax.block_until_ready((tokens, carry))
    times.append(time.perf_counter() - t0)
    if len(times) >= 5 and time.perf_counter() - start > budget_s:
      break
  return np.asarray(times)


def profile_mode(fn, variables, carry, obs, steps: int, log_dir: str) -> profiling.StepProfile:
  """``profiling.profile_steps`` of ``steps`` steps of ``fn`` (already compiled), the carry
  passed on from step to step as in :func:`time_mode`."""
  held = [carry]

  def step():
    tokens, held[0] = fn(variables, held[0], obs)
    return tokens, held[0]

  jax.block_until_ready(step())
  return profiling.profile_steps(step, steps, log_dir)


def bound_columns(cell, step_s: float, dtype: str, peaks: tuple[float, float]) -> dict:
  """A timed cell's roofline figures (``roofline.of_jitted``; one more compile)."""
  bounds = roofline.of_jitted(cell[0], cell[1:], step_s, dtype, *peaks)
  return {"gflop": bounds.flops / 1e9, "gb": bounds.bytes_moved / 1e9,
          "peak_tflops": bounds.peak_tflops, "peak_gbps": bounds.peak_gbps, "mfu": bounds.mfu,
          "bandwidth_bound_ms": 1e3 * bounds.memory_bound_s,
          "bandwidth_use": bounds.bandwidth_use}


def latency_rows(config_name: str, dtypes, batches, compare_batches, modes, iters: int,
                 budget_s: float, batch_norms=("unfolded",), command_buffers=("defaults",),
                 profile_steps: int = 0, profile_dir: str | None = None,
                 with_bounds: bool = False, peaks: tuple[float, float] = (0.0, 0.0),
                 parameter_casts=("in_step",)):
  """One row per (dtype, batch norm, command buffers, parameter cast, mode, batch) (module
  docstring; ``parameter_casts``: :data:`PARAMETER_CASTS`, "-" for float32); with
  ``profile_steps`` > 0 each row also holds its ``profile`` (``StepProfile.to_dict``), with
  ``with_bounds`` its roofline figures (``peaks``: TFLOP/s and GB/s overrides, 0: by device
  kind)."""
  config = configs.get_config(config_name)
  network = models.build_network(config.model)
  variables = jax.jit(lambda r: models.init_variables(network, config.model, r))(
      jax.random.PRNGKey(0))
  steps = config.model.time_sequence_length + 2
  rows = []
  for dtype in dtypes:
    reference = None  # the unfolded policy's cached tokens on the check episode
    for batch_norm in batch_norms:
      policy = SequencePolicy(config, variables, dtype=dtype,
                              fold_batch_norm=batch_norm == "folded")
      for buffers in command_buffers:
        steppers = make_steppers(policy, compile_options.command_buffer_options(buffers))
        tokens = episode_tokens(policy, steppers, steps, modes)
        agree = all(np.array_equal(tokens["cached"], v) for v in tokens.values())
        if batch_norm == "unfolded" and reference is None:
          reference = tokens["cached"]
        same = (float(np.mean(tokens["cached"] == reference)) if reference is not None
                else None)
        base = {"dtype": dtype, "batch_norm": batch_norm, "command_buffers": buffers,
                "modes_agree": agree, "tokens_as_unfolded": same}
        print(f"[{dtype} {batch_norm} {buffers}] modes agree: {agree}; tokens as unfolded: "
              f"{same}", flush=True)
        casts = parameter_casts if dtype != "float32" else ("-",)
        for cast, mode in ((c, m) for c in casts for m in modes):
          params = policy.cast_variables if cast == "once" else policy.variables
          for batch in batches if mode == "cached" else compare_batches:
            row = dict(base, parameters=cast, mode=mode, batch=batch)
            cell = (steppers[mode], params, initial_carry(policy, mode, batch),
                    random_observation(policy, batch))
            try:
              t = time_mode(*cell, warmup=3, iters=iters, budget_s=budget_s)
              if profile_steps:
                found = profile_mode(*cell, profile_steps, profile_dir)
            except Exception as e:  # pylint: disable=broad-except  (OOM at large batches)
              row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:80]}"
            else:
              p50, p90 = np.percentile(t, 50), np.percentile(t, 90)
              row.update(steps=len(t), p50_ms=1e3 * p50, p90_ms=1e3 * p90,
                         obs_per_s=batch / p50)
              if profile_steps:
                row["profile"] = found.to_dict()
              if with_bounds:
                row.update(bound_columns(cell, p50, dtype, peaks))
            rows.append(row)
            print({k: v for k, v in row.items() if k != "profile"}, flush=True)
  return rows


def sim_rows(config_name: str, worlds: int, steps: int, dtypes=("float32",)):
  """Control steps/s of the jitted evaluation scan: the policy computing in each of ``dtypes``
  + physics + render, and the random policy (physics + render only), ``worlds`` worlds at the
  policy's image size."""
  from robotics_transformer.evaluation import agents, runner
  from robotics_transformer.sim import suites
  from robotics_transformer.sim.env import ClassroomEnv, EnvConfig
  from robotics_transformer.sim.tasks import unique_instructions
  config = configs.get_config(config_name)
  network = models.build_network(config.model)
  variables = jax.jit(lambda r: models.init_variables(network, config.model, r))(
      jax.random.PRNGKey(0))
  policies = {dtype: SequencePolicy(config, variables, dtype=dtype) for dtype in dtypes}
  tasks = suites.BACKGROUND_TASKS
  h, w, _ = policies[dtypes[0]].image_shape
  emb = np.random.default_rng(0).normal(
      size=(len(unique_instructions(tasks)), specs.EMBEDDING_SIZE))
  env = ClassroomEnv(tasks, worlds, EnvConfig(height=h, width=w),
                     embeddings=emb.astype(np.float32))
  rows = []
  for agent in [agents.policy_agent(policy, (h, w), name=f"RT-1 ({config_name}, {dtype})")
                for dtype, policy in policies.items()] + [agents.random_agent()]:
    run = runner.EpisodeRunner(env, agent, steps)
    ids = np.arange(worlds) % len(tasks)
    run.run(ids, jax.random.key(0))                      # compile + warm-up
    t0 = time.perf_counter()
    run.run(ids, jax.random.key(1))
    dt = time.perf_counter() - t0
    rows.append({"agent": agent.name, "worlds": worlds, "steps": steps, "seconds": dt,
                 "control_steps_per_s": worlds * steps / dt})
    print(rows[-1], flush=True)
  return rows


def markdown(rows, sims, header: str) -> str:
  lines = [header, "", "| dtype | batch norm | command buffers | parameters cast | mode | batch "
           "| p50 ms | p90 ms | obs/s | steps timed |", "|" + " --- |" * 10]
  for r in rows:
    lead = (f"| {r['dtype']} | {r['batch_norm']} | {r['command_buffers']} | {r['parameters']} | "
            f"{r['mode']} | {r['batch']} |")
    if "error" in r:
      lines.append(f"{lead} {r['error']} | | | |")
    else:
      lines.append(f"{lead} {r['p50_ms']:.2f} | {r['p90_ms']:.2f} | {r['obs_per_s']:.0f} | "
                   f"{r['steps']} |")
  checks = sorted({(r["dtype"], r["batch_norm"], r["command_buffers"], r["modes_agree"],
                    r["tokens_as_unfolded"]) for r in rows}, key=str)
  lines.append("")
  lines.append(f"Modes {', '.join(sorted({r['mode'] for r in rows}))} give identical action "
               "tokens: " + ", ".join(
      f"{d} {b} {c}: {a}" for d, b, c, a, _ in checks))
  folded = [(d, c, t) for d, b, c, _, t in checks if b == "folded" and t is not None]
  if folded:
    lines.append("Folded policy's check-episode tokens equal to the unfolded policy's: " +
                 ", ".join(f"{d} {c}: {100 * t:.1f}%" for d, c, t in folded))
  bounded = [r for r in rows if "bandwidth_bound_ms" in r]
  if bounded:
    lines += ["", "| dtype | batch norm | command buffers | parameters cast | mode | batch "
              "| GFLOP/step | peak TFLOP/s | MFU | GB/step | peak GB/s | bandwidth bound ms "
              "| bandwidth use |", "|" + " --- |" * 13]
    num = lambda x, spec: "-" if x != x else format(x, spec)  # NaN -> "-"
    pct = lambda x, spec: "-" if x != x else format(100 * x, spec) + "%"
    for r in bounded:
      lines.append(
          f"| {r['dtype']} | {r['batch_norm']} | {r['command_buffers']} | {r['parameters']} | "
          f"{r['mode']} | {r['batch']} | {num(r['gflop'], '.3g')} | {num(r['peak_tflops'], '.1f')} | "
          f"{pct(r['mfu'], '.2f')} | {num(r['gb'], '.3g')} | "
          f"{num(r['peak_gbps'], '.0f')} | {num(r['bandwidth_bound_ms'], '.3f')} | "
          f"{pct(r['bandwidth_use'], '.1f')} |")
  for r in rows:
    if "profile" in r:
      cell = (f"{r['dtype']} {r['batch_norm']} {r['command_buffers']} parameters "
              f"{r['parameters']} {r['mode']} batch {r['batch']}")
      lines += ["", profiling.markdown(profiling.StepProfile.from_dict(r["profile"]), cell)]
  if sims:
    lines += ["", "| evaluation loop | worlds | steps | control steps/s |", "| --- | --- | --- | --- |"]
    lines += [f"| {s['agent']} + physics + render | {s['worlds']} | {s['steps']} | "
              f"{s['control_steps_per_s']:.1f} |" for s in sims]
  return "\n".join(lines)


def define_flags(fv: flags.FlagValues) -> None:
  flags.DEFINE_enum("config", "rt1", list(configs.CONFIG_NAMES), "Model config.",
                    flag_values=fv)
  flags.DEFINE_list("dtypes", ["float32", "bfloat16"], "Compute dtypes.", flag_values=fv)
  flags.DEFINE_list("batch_sizes", ["1", "64", "256", "1024"], "Batches of the cached policy.",
                    flag_values=fv)
  flags.DEFINE_list("compare_batch_sizes", ["1", "64"], "Batches of the rewindow/sequential "
                    "modes (each batch is a compile).", flag_values=fv)
  flags.DEFINE_list("modes", list(MODES), "Policy modes.", flag_values=fv)
  flags.DEFINE_list("batch_norm", ["unfolded"], "unfolded/folded: the EfficientNet's "
                    "BatchNorms as trained, or folded into its convolutions.", flag_values=fv)
  flags.DEFINE_list("command_buffers", ["defaults"], "defaults/off/all: XLA's command buffers "
                    "(CUDA graphs; GPU only).", flag_values=fv)
  flags.DEFINE_list("parameter_cast", ["in_step"], "in_step/once: a bfloat16 policy steps with "
                    "its parameters as stored, cast inside every step (what SequencePolicy.step "
                    "runs), or cast to bfloat16 once (SequencePolicy.cast_variables).",
                    flag_values=fv)
  flags.DEFINE_integer("iters", 100, "Timed steps per cell (at most).", lower_bound=1,
                       flag_values=fv)
  flags.DEFINE_float("budget_s", 4.0, "Timing budget per cell (seconds).", lower_bound=0.0,
                     flag_values=fv)
  flags.DEFINE_bool("sim", False, "Also time the evaluation loop.", flag_values=fv)
  cli.define_num_worlds(64, fv)
  flags.DEFINE_integer("sim_steps", 30, "Control steps of the evaluation-loop timing.",
                       lower_bound=1, flag_values=fv)
  flags.DEFINE_integer("profile_steps", 0, "Trace this many more steps of every cell with "
                       "jax.profiler and append where their time goes (0: no trace).",
                       lower_bound=0, flag_values=fv)
  flags.DEFINE_string("profile_dir", None, "Where the traces go (required with "
                      "--profile_steps).", flag_values=fv)
  flags.DEFINE_bool("roofline", False, "Also compile every cell ahead of time and report its "
                    "MFU and memory-bandwidth bound (one more compile per cell).",
                    flag_values=fv)
  flags.DEFINE_float("peak_tflops", 0.0, "Peak TFLOP/s for the MFU (0: by device kind).",
                     lower_bound=0.0, flag_values=fv)
  flags.DEFINE_float("peak_gbps", 0.0, "Peak memory bandwidth in GB/s for the bandwidth bound "
                     "(0: by device kind).", lower_bound=0.0, flag_values=fv)
  flags.DEFINE_string("out", None, "Write the table (and a .json next to it).", flag_values=fv)
  flags.register_multi_flags_validator(
      ["profile_steps", "profile_dir"],
      lambda v: not v["profile_steps"] or v["profile_dir"] is not None,
      "--profile_dir: expected a folder with --profile_steps > 0, got none", flag_values=fv)
  cli.require_choices("modes", MODES, fv)
  cli.require_choices("batch_norm", BATCH_NORMS, fv)
  cli.require_choices("command_buffers", compile_options.COMMAND_BUFFER_CHOICES, fv)
  cli.require_choices("parameter_cast", PARAMETER_CASTS, fv)


def main(argv=None) -> int:
  args = cli.parse_flags(define_flags, argv, __doc__)
  modes = list(args.modes)
  device = jax.devices()[0]
  header = (f"#### policy_latency: {datetime.date.today()}, {device.device_kind} "
            f"({device.platform}), jax {jax.__version__}, host {platform.node()}; config "
            f"{args.config}, random weights\n`python benchmarks/policy_latency.py "
            f"{' '.join(sys.argv[1:] if argv is None else argv)}`")
  rows = latency_rows(args.config, list(args.dtypes), [int(b) for b in args.batch_sizes],
                      [int(b) for b in args.compare_batch_sizes], modes, args.iters,
                      args.budget_s, list(args.batch_norm), list(args.command_buffers),
                      args.profile_steps, args.profile_dir, args.roofline,
                      (args.peak_tflops, args.peak_gbps), list(args.parameter_cast))
  sims = (sim_rows(args.config, args.num_worlds, args.sim_steps, list(args.dtypes)) if args.sim
          else [])
  text = markdown(rows, sims, header)
  print(text)
  if args.out:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
      f.write(text + "\n")
    with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
      json.dump({"latency": rows, "sim": sims}, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
