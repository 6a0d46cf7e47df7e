"""RT-1 policy latency on an accelerator: the cached one-pass policy against (a) re-encoding
the whole window every step and (b) the original's 11 sequential transformer passes; plus,
with ``--sim``, the evaluation loop's control steps/s (policy + physics + render).

::

    python benchmarks/policy_latency.py --out=/tmp/policy_latency.md
    python benchmarks/policy_latency.py --sim --out=/tmp/policy_latency.md

Per (dtype, mode, batch): p50 / p90 of the per-step wall time (each step ends with
``block_until_ready``; warm-up steps first, the state carried from step to step) and the
throughput batch / p50. Before timing, the three modes' actions are checked equal on a short
episode (the table says whether they were). Needs jax, flax, numpy and ml_collections; the
``--sim`` part also mujoco/mjx/warp, tqdm and imageio. Random weights (latency does not depend
on their values).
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

from robotics_transformer import cli, configs, models, specs
from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy, random_observation

MODES = ("cached", "rewindow", "sequential")


def make_steppers(policy: SequencePolicy) -> dict[str, Callable]:
  """mode -> jitted ``(variables, carry, observation) -> (tokens, carry)``."""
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

  return {"cached": jax.jit(cached), "rewindow": jax.jit(rewindow),
          "sequential": jax.jit(sequential)}


def initial_carry(policy: SequencePolicy, mode: str, batch: int):
  if mode == "rewindow":  # a window of T zero frames
    return models.dummy_observations(policy.config.model, batch)
  return policy.initial_state(batch)


def modes_agree(policy: SequencePolicy, steppers, steps: int) -> bool:
  """Do the three modes give the same action tokens over a full window (batch 1, so the
  batch-1 timing reuses the compiled programs)?

  ``rewindow`` starts from a window of zero frames, so it matches the cache only once the
  window holds ``T`` real frames: compare from step ``T - 1`` on.
  """
  outs = {}
  for mode, fn in steppers.items():
    carry = initial_carry(policy, mode, 1)
    seq = []
    for i in range(steps):
      tokens, carry = fn(policy.variables, carry, random_observation(policy, 1, seed=i))
      seq.append(np.asarray(tokens))
    outs[mode] = np.stack(seq)[policy.time_sequence_length - 1:]
  return all(np.array_equal(outs["cached"], v) for v in outs.values())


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


def latency_rows(config_name: str, dtypes, batches, compare_batches, modes, iters: int,
                 budget_s: float):
  config = configs.get_config(config_name)
  network = models.build_network(config.model)
  variables = jax.jit(lambda r: models.init_variables(network, config.model, r))(
      jax.random.PRNGKey(0))
  rows = []
  for dtype in dtypes:
    policy = SequencePolicy(config, variables, dtype=dtype)
    steppers = make_steppers(policy)
    agree = modes_agree(policy, steppers, policy.time_sequence_length + 2)
    print(f"[{dtype}] modes agree: {agree}", flush=True)
    for mode in modes:
      for batch in batches if mode == "cached" else compare_batches:
        try:
          t = time_mode(steppers[mode], policy.variables, initial_carry(policy, mode, batch),
                        random_observation(policy, batch), warmup=3, iters=iters,
                        budget_s=budget_s)
        except Exception as e:  # pylint: disable=broad-except  (OOM at large batches)
          rows.append({"dtype": dtype, "mode": mode, "batch": batch, "error":
                       f"{type(e).__name__}: {str(e).splitlines()[0][:80]}",
                       "modes_agree": agree})
          print(rows[-1], flush=True)
          continue
        p50, p90 = np.percentile(t, 50), np.percentile(t, 90)
        rows.append({"dtype": dtype, "mode": mode, "batch": batch, "steps": len(t),
                     "p50_ms": 1e3 * p50, "p90_ms": 1e3 * p90, "obs_per_s": batch / p50,
                     "modes_agree": agree})
        print(rows[-1], flush=True)
  return rows


def sim_rows(config_name: str, worlds: int, steps: int):
  """Control steps/s of the jitted evaluation scan: the policy + physics + render, and the random
  policy (physics + render only), ``worlds`` worlds at the policy's image size."""
  from robotics_transformer.evaluation import agents, runner
  from robotics_transformer.sim import suites
  from robotics_transformer.sim.env import ClassroomEnv, EnvConfig
  from robotics_transformer.sim.tasks import unique_instructions
  config = configs.get_config(config_name)
  network = models.build_network(config.model)
  variables = jax.jit(lambda r: models.init_variables(network, config.model, r))(
      jax.random.PRNGKey(0))
  policy = SequencePolicy(config, variables)
  tasks = suites.BACKGROUND_TASKS
  h, w, _ = policy.image_shape
  emb = np.random.default_rng(0).normal(
      size=(len(unique_instructions(tasks)), specs.EMBEDDING_SIZE))
  env = ClassroomEnv(tasks, worlds, EnvConfig(height=h, width=w),
                     embeddings=emb.astype(np.float32))
  rows = []
  for agent in (agents.policy_agent(policy, (h, w), name=f"RT-1 ({config_name})"),
                agents.random_agent()):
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
  lines = [header, "", "| dtype | mode | batch | p50 ms | p90 ms | obs/s | steps timed |",
           "| --- | --- | --- | --- | --- | --- | --- |"]
  for r in rows:
    if "error" in r:
      lines.append(f"| {r['dtype']} | {r['mode']} | {r['batch']} | {r['error']} | | | |")
    else:
      lines.append(f"| {r['dtype']} | {r['mode']} | {r['batch']} | {r['p50_ms']:.2f} | "
                   f"{r['p90_ms']:.2f} | {r['obs_per_s']:.0f} | {r['steps']} |")
  agree = sorted({(r["dtype"], r["modes_agree"]) for r in rows})
  lines.append("")
  lines.append("Modes give identical action tokens: " +
               ", ".join(f"{d}: {a}" for d, a in agree))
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
  flags.DEFINE_integer("iters", 100, "Timed steps per cell (at most).", lower_bound=1,
                       flag_values=fv)
  flags.DEFINE_float("budget_s", 4.0, "Timing budget per cell (seconds).", lower_bound=0.0,
                     flag_values=fv)
  flags.DEFINE_bool("sim", False, "Also time the evaluation loop.", flag_values=fv)
  cli.define_num_worlds(64, fv)
  flags.DEFINE_integer("sim_steps", 30, "Control steps of the evaluation-loop timing.",
                       lower_bound=1, flag_values=fv)
  flags.DEFINE_string("out", None, "Write the table (and a .json next to it).", flag_values=fv)
  cli.require_choices("modes", MODES, fv)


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
                      args.budget_s)
  sims = sim_rows(args.config, args.num_worlds, args.sim_steps) if args.sim else []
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
