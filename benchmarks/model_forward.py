"""Forward-pass timing of an RT-1 config (the training call over a T-frame window, eval mode).

  python benchmarks/model_forward.py --config=rt1 --batch_sizes=1,32 --dtypes=float32,bfloat16 \\
      --out=/tmp/forward.md [--notes=WORKSPACE_NOTES.md]

Prints a Markdown table (median and p90 milliseconds per call, windows/s) and writes it to
``--out``; with ``--notes`` the table is appended to that file with the date, device and command.
"""

from __future__ import annotations

import datetime
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from robotics_transformer import cli, configs, models, specs

from records import publish


def time_call(fn, *args, warmup: int = 3, repeats: int = 20) -> list[float]:
  for _ in range(warmup):
    jax.block_until_ready(fn(*args))
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - start)
  return times


def bench(config_name: str, batch: int, dtype: str, repeats: int, variables) -> dict:
  config = configs.get_config(config_name)
  config.model.dtype = dtype
  network = models.build_network(config.model)
  rng = np.random.default_rng(0)
  t = config.model.time_sequence_length
  obs_spec = specs.rt1_observation_spec(config.model.image_height, config.model.image_width)
  obs = {k: jnp.asarray(v) for k, v in specs.random_values(obs_spec, (batch, t), rng).items()}
  actions = models.dummy_actions(network, batch, t)
  forward = jax.jit(lambda v, o, a: network.apply(v, o, a)["action_logits"])
  times = time_call(forward, variables, obs, actions, repeats=repeats)
  median = statistics.median(times)
  return {
      "config": config_name, "batch": batch, "dtype": dtype,
      "median_ms": 1e3 * median, "p90_ms": 1e3 * float(np.percentile(times, 90)),
      "windows_per_s": batch / median,
  }


def format_table(rows: list[dict]) -> str:
  lines = ["| config | batch | dtype | median ms | p90 ms | windows/s |",
           "| --- | ---: | --- | ---: | ---: | ---: |"]
  lines += [f"| {r['config']} | {r['batch']} | {r['dtype']} | {r['median_ms']:.2f} | "
            f"{r['p90_ms']:.2f} | {r['windows_per_s']:.1f} |" for r in rows]
  return "\n".join(lines)


def define_flags(fv: flags.FlagValues) -> None:
  flags.DEFINE_enum("config", "rt1", list(configs.CONFIG_NAMES), "Model config.",
                    flag_values=fv)
  flags.DEFINE_list("batch_sizes", ["1", "32"], "Batch sizes.", flag_values=fv)
  flags.DEFINE_list("dtypes", ["float32", "bfloat16"], "Compute dtypes.", flag_values=fv)
  flags.DEFINE_integer("repeats", 20, "Timed calls per row.", lower_bound=1, flag_values=fv)
  flags.DEFINE_string("out", None, "Write the table to this file.", flag_values=fv)
  flags.DEFINE_string("notes", None, "Append a dated record to this notes file.",
                      flag_values=fv)


def main(argv: list[str] | None = None) -> None:
  args = cli.parse_flags(define_flags, argv, __doc__)
  device = jax.devices()[0].device_kind
  header = (f"\n### Forward pass, {args.config} ({datetime.date.today()}, {device})\n\n"
            f"Command: `python {' '.join(sys.argv)}` — the training call over a "
            f"{configs.get_config(args.config).model.time_sequence_length}-frame window, eval "
            f"mode, jitted, {args.repeats} timed calls after 3 warm-ups.\n\n")
  # One initialisation serves every row: parameters are float32 whatever the compute dtype.
  model_cfg = configs.get_config(args.config).model
  variables = models.init_variables(models.build_network(model_cfg), model_cfg,
                                    jax.random.PRNGKey(0))
  rows = []
  for dtype in args.dtypes:
    for batch in args.batch_sizes:
      rows.append(bench(args.config, int(batch), dtype, args.repeats, variables))
      # Written after every row: a run stopped at a time limit keeps what it measured.
      record = header + format_table(rows) + "\n"
      print(format_table(rows[-1:]).splitlines()[-1], flush=True)
      if args.out:
        with open(args.out, "w") as f:
          f.write(record)
  publish(record, notes=args.notes)


if __name__ == "__main__":
  main()
