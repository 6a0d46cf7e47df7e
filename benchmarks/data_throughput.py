"""Input-pipeline throughput: decoded training windows/s and frames/s vs worker threads.

Writes (once, cached in --data_dir; an interrupted write resumes) a synthetic RLDS set in the
fractal20220817_data schema with 256 x 320 JPEG frames, then runs the real training pipeline
(`robotics_transformer.data.pipeline.make_train_iterator`: read, parse, decode, window, shuffle,
batch, place as global jax.Arrays) for each worker count and prints a table. The first batches
of each run (segment loading, compilation of nothing) are excluded by --warmup_batches.

Columns: windows/s (training examples of T frames delivered), frames/s (= T x windows/s, the
frames the model consumes), decoded frames/s (JPEG decodes per second; one per step and epoch,
so equal to windows/s in steady state), and windows/s per worker.

Example (what WORKSPACE_NOTES.md records):
  python benchmarks/data_throughput.py --workers=1,2 --episodes=48
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import tempfile
import time

import jax
from tqdm import tqdm

from robotics_transformer.data import config as config_lib
from robotics_transformer.data import image_ops, pipeline, synthetic

from records import NOTES


def _cpu_name() -> str:
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or "unknown CPU"


def _decode_rate(folder: str, seconds: float = 2.0) -> float:
  """Single-thread JPEG decodes/s of the dataset's frames (no pipeline around it)."""
  from robotics_transformer.data.sources import EpisodeSource
  images = EpisodeSource(folder).read(0, ["steps/observation/image"])["steps/observation/image"]
  count, start = 0, time.perf_counter()
  while time.perf_counter() - start < seconds:
    image_ops.decode_image(images[count % len(images)])
    count += 1
  return count / (time.perf_counter() - start)


def _run(folder: str, workers: int, args: argparse.Namespace) -> dict[str, float]:
  cfg = config_lib.get_config()
  cfg.datasets.fractal.dataset = folder
  cfg.datasets.fractal.train_split = "train"
  cfg.batch_size = args.batch_size
  cfg.num_workers = workers
  cfg.segment_episodes = args.segment_episodes
  cfg.crop_augmentation = args.crop
  cfg.photometric.enabled = args.photometric
  with pipeline.make_train_iterator(cfg) as iterator:
    for _ in range(args.warmup_batches):
      jax.block_until_ready(next(iterator))
    start = time.perf_counter()
    for _ in tqdm(range(args.batches), desc=f"{workers} workers", leave=False):
      jax.block_until_ready(next(iterator))
    elapsed = time.perf_counter() - start
  windows = args.batches * args.batch_size / elapsed
  return {"windows": windows, "frames": windows * cfg.time_sequence_length,
          "decoded": windows, "per_worker": windows / workers}


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("--data_dir", default=os.path.join(tempfile.gettempdir(),
                                                         "rt1_data_throughput"),
                      help="where the synthetic set is written (reused if present)")
  parser.add_argument("--episodes", type=int, default=48)
  parser.add_argument("--min_steps", type=int, default=30)
  parser.add_argument("--max_steps", type=int, default=50)
  parser.add_argument("--workers", default="1,2", help="comma-separated worker counts")
  parser.add_argument("--batch_size", type=int, default=32)
  parser.add_argument("--batches", type=int, default=40, help="timed batches per run")
  parser.add_argument("--warmup_batches", type=int, default=5)
  parser.add_argument("--segment_episodes", type=int, default=16)
  parser.add_argument("--crop", action="store_true", help="pipeline pad-then-crop on")
  parser.add_argument("--photometric", action="store_true", help="photometric jitter on")
  parser.add_argument("--no_record", action="store_true",
                      help="do not append the table to WORKSPACE_NOTES.md")
  args = parser.parse_args()

  name = f"synthetic_fractal_{args.episodes}x{args.min_steps}_{args.max_steps}"
  folder = synthetic.write_synthetic_dataset(
      args.data_dir, name, num_episodes=args.episodes,
      steps_per_episode=(args.min_steps, args.max_steps), image_shape=(256, 320, 3),
      episodes_per_shard=16, progress=True, seed=0)
  load_before = os.getloadavg()[0]
  decode_rate = _decode_rate(folder)
  rows = []
  for workers in [int(w) for w in args.workers.split(",")]:
    rows.append((workers, _run(folder, workers, args)))

  device = jax.devices()[0]
  header = (f"{datetime.date.today().isoformat()}, {_cpu_name()} ({os.cpu_count()} cores), "
            f"devices: {len(jax.devices())} x {device.device_kind}; batch {args.batch_size} "
            f"windows of 6 frames at 256 x 320, {args.episodes} episodes of "
            f"{args.min_steps}-{args.max_steps} steps, crop={args.crop}, "
            f"photometric={args.photometric}; 1-min load average before the runs "
            f"{load_before:.1f} (shared machine)")
  lines = [
      "| workers | windows/s | frames/s (x6) | decoded frames/s | windows/s per worker |",
      "| --- | --- | --- | --- | --- |",
      *[f"| {w} | {r['windows']:.0f} | {r['frames']:.0f} | {r['decoded']:.0f} | "
        f"{r['per_worker']:.0f} |" for w, r in rows],
      f"| JPEG decode only, 1 thread | | | {decode_rate:.0f} | |",
  ]
  flags = [f"--workers={args.workers}"]
  for key, value in vars(args).items():
    if key in ("workers", "data_dir", "no_record") or value == parser.get_default(key):
      continue
    flags.append(f"--{key}" if value is True else f"--{key}={value}")
  command = "python benchmarks/data_throughput.py " + " ".join(flags)
  print(header)
  print("\n".join(lines))
  if not args.no_record:
    with open(NOTES, "a") as f:
      f.write(f"\n#### data_throughput: {header}\n`{command}`\n\n" + "\n".join(lines)
              + "\n")
    print(f"appended to {NOTES}")


if __name__ == "__main__":
  main()
