"""Classroom simulator throughput: control steps/s vs number of worlds and image size.

One control step = one action applied to every world, ``substeps`` MuJoCo MJX (Warp) physics
steps (3 Hz control at a 1/60 s timestep: 20) and ONE head-camera render per world, all inside
one jitted ``jax.lax.scan`` driven by the scripted expert (its contacts and grasps are the
representative workload; ``--agent=random`` sends random small moves instead). Worlds whose
episode ended keep being simulated (then frozen), so the cost per step is constant.

Reported per configuration: compile time of the scan (first call, includes Warp kernel
compilation on a fresh machine), then the median over ``--repeats`` timed scans of
``--steps`` control steps: control steps/s (= worlds x steps / seconds), and, with
``--breakdown``, physics-only and render-only times per control step.

Examples:
  python benchmarks/sim_throughput.py --num_worlds=2,8 --image_size=32x40,64x80 --steps=4     # CPU
  python benchmarks/sim_throughput.py --num_worlds=256,1024 --image_size=128x160,256x320 \\
      --steps=30 --breakdown --out=/tmp/sim_throughput.md                          # H100

The table goes to stdout, to ``--out`` (markdown) if given, and is appended with the date,
device and command to WORKSPACE_NOTES.md unless ``--no_notes``.
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags
from tqdm import tqdm

from robotics_transformer import cli, specs
from robotics_transformer.sim import robot as robot_lib
from robotics_transformer.sim import suites
from robotics_transformer.sim.env import ClassroomEnv, EnvConfig
from robotics_transformer.sim.experts import ScriptedExpert
from robotics_transformer.sim.rollout import rollout
from robotics_transformer.sim.tasks import unique_instructions

from records import NOTES, publish


def _device_name() -> str:
  device = jax.devices()[0]
  if device.platform != "cpu":
    return f"{device.device_kind} ({device.platform})"
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return f"CPU {line.split(':', 1)[1].strip()} x{os.cpu_count()}"
  except OSError:
    pass
  return f"CPU {platform.processor()} x{os.cpu_count()}"


def _random_agent(num_worlds: int):
  def act(agent_state, env_state, rng):
    del env_state
    action = robot_lib.zero_action(num_worlds)
    action["world_vector"] = 0.3 * jax.random.uniform(rng, (num_worlds, 3), minval=-1,
                                                      maxval=1)
    return action, agent_state
  return act


def _timed(fn, *args, repeats: int) -> tuple[float, list[float]]:
  start = time.perf_counter()
  jax.block_until_ready(fn(*args))
  compile_s = time.perf_counter() - start
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - start)
  return compile_s, times


def measure(num_worlds: int, height: int, width: int, args: flags.FlagValues) -> dict:
  tasks = suites.seen_tasks()
  embeddings = np.zeros((len(unique_instructions(tasks)), specs.EMBEDDING_SIZE), np.float32)
  env = ClassroomEnv(tasks, num_worlds, EnvConfig(height=height, width=width),
                     embeddings=embeddings)
  task_ids = jnp.asarray(np.random.default_rng(0).integers(0, len(tasks), num_worlds),
                         jnp.int32)
  state = env.reset(jax.random.key(0), task_ids)
  if args.agent == "expert":
    expert = ScriptedExpert(env)
    act, agent_state = expert.act, expert.init(state, jax.random.key(1))
  else:
    act, agent_state = _random_agent(num_worlds), jnp.int32(0)

  @jax.jit
  def scan(env_state, agent):
    final, _, _ = rollout(env, act, agent, env_state, jax.random.key(2), args.steps,
                          record_images=False)
    return final.image, final.data.qpos

  compile_s, times = _timed(scan, state, agent_state, repeats=args.repeats)
  seconds = statistics.median(times)
  row = {"worlds": num_worlds, "image": f"{height}x{width}", "substeps": env.substeps,
         "compile_s": compile_s, "step_ms": 1e3 * seconds / args.steps,
         "steps_per_s": num_worlds * args.steps / seconds}
  if args.breakdown:
    @jax.jit
    def physics(data):
      return env.simulate(data).qpos

    @jax.jit
    def render(env_state):
      return env.render(env_state.data, env_state.setup.background)[0]

    _, physics_times = _timed(physics, state.data, repeats=args.repeats)
    _, render_times = _timed(render, state, repeats=args.repeats)
    row["physics_ms"] = 1e3 * statistics.median(physics_times)
    row["render_ms"] = 1e3 * statistics.median(render_times)
  return row


def _table(rows: list[dict], breakdown: bool) -> str:
  head = "| worlds | image | substeps | compile s | ms / control step | control steps/s |"
  rule = "|---:|---|---:|---:|---:|---:|"
  if breakdown:
    head += " physics ms | render ms |"
    rule += "---:|---:|"
  lines = [head, rule]
  for r in rows:
    line = (f"| {r['worlds']} | {r['image']} | {r['substeps']} | {r['compile_s']:.1f} | "
            f"{r['step_ms']:.1f} | {r['steps_per_s']:,.0f} |")
    if breakdown:
      line += f" {r['physics_ms']:.1f} | {r['render_ms']:.1f} |"
    lines.append(line)
  return "\n".join(lines)


def define_flags(fv: flags.FlagValues) -> None:
  flags.DEFINE_list("num_worlds", ["4", "16"], "World counts.", flag_values=fv)
  flags.DEFINE_list("image_size", ["64x80"], "HEIGHTxWIDTH image sizes (RT-1: 256x320).",
                    flag_values=fv)
  flags.DEFINE_integer("steps", 6, "Control steps per timed scan.", lower_bound=1,
                       flag_values=fv)
  flags.DEFINE_integer("repeats", 2, "Timed scans (median reported).", lower_bound=1,
                       flag_values=fv)
  flags.DEFINE_enum("agent", "expert", ["expert", "random"], "Who acts.", flag_values=fv)
  flags.DEFINE_bool("breakdown", False, "Also time physics alone and rendering alone.",
                    flag_values=fv)
  flags.DEFINE_string("out", None, "Write the markdown table here.", flag_values=fv)
  flags.DEFINE_bool("no_notes", False, "Do not append the record to WORKSPACE_NOTES.md.",
                    flag_values=fv)
  flags.register_validator("num_worlds", lambda v: all(w.isdigit() and int(w) > 0 for w in v),
                           "--num_worlds: positive integers", flag_values=fv)
  flags.register_validator("image_size", lambda v: [cli.ImageSizeParser().parse(x) for x in v],
                           "--image_size: HEIGHTxWIDTH sizes", flag_values=fv)


def main(argv=None) -> None:
  args = cli.parse_flags(define_flags, argv, __doc__)
  worlds = [int(w) for w in args.num_worlds]
  sizes = [cli.ImageSizeParser().parse(s) for s in args.image_size]
  configs = [(n, h, w) for n in worlds for h, w in sizes]
  rows = []
  for n, h, w in tqdm(configs, desc="configurations"):
    rows.append(measure(n, h, w, args))
    tqdm.write(_table(rows[-1:], args.breakdown).splitlines()[-1])
  table = _table(rows, args.breakdown)
  command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv or sys.argv[1:])])
  record = (f"\n### Simulator throughput, {datetime.date.today().isoformat()}, "
            f"{_device_name()}\n\n`{command}` (agent: {args.agent}, {args.steps} control "
            f"steps per scan, median of {args.repeats})\n\n{table}\n")
  publish(record, out=args.out, notes=None if args.no_notes else NOTES)


if __name__ == "__main__":
  main()
