"""Forward-pass timing of an RT-1 config (the training call over a T-frame window, eval mode).

  python benchmarks/model_forward.py --config=rt1 --batch=1,32 --dtype=float32,bfloat16 \
      --out=/tmp/forward.md [--notes=WORKSPACE_NOTES.md]

Prints a Markdown table (median and p90 milliseconds per call, windows/s) and writes it to
``--out``; with ``--notes`` the table is appended to that file with the date, device and command.
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from robotics_transformer import configs, models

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
  obs = {
      "image": jnp.asarray(rng.integers(0, 256, (batch, t, config.model.image_height,
                                                 config.model.image_width, 3), np.uint8)),
      "natural_language_embedding": jnp.asarray(rng.normal(size=(batch, t, 512)), jnp.float32),
  }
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


def main(argv: list[str] | None = None) -> None:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--config", default="rt1", choices=configs.CONFIG_NAMES)
  parser.add_argument("--batch", default="1,32", help="comma-separated batch sizes")
  parser.add_argument("--dtype", default="float32,bfloat16", help="comma-separated dtypes")
  parser.add_argument("--repeats", type=int, default=20)
  parser.add_argument("--out", help="write the table to this file")
  parser.add_argument("--notes", help="append a dated record to this notes file")
  args = parser.parse_args(argv)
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
  for dtype in args.dtype.split(","):
    for batch in args.batch.split(","):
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
