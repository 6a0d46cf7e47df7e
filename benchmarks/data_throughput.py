"""Input-pipeline throughput: training windows/s vs dataset size and worker threads.

Writes (once, cached in --data_dir; an interrupted write resumes) one synthetic RLDS set in the
fractal20220817_data schema per --episodes value, with --image_size JPEG frames and
--episodes_per_shard episodes per TFRecord shard, then runs the real training pipeline
(`robotics_transformer.data.pipeline.make_train_iterator`: read, parse, decode, window, shuffle,
batch, place as global jax.Arrays) for each (dataset size, worker count) and prints a table. The
first batches of each run (the first segment's loading) are excluded by --warmup_batches; their
time is the "first batches" column. --repeats > 1 runs every configuration that many times,
interleaved (size A, size B, A, B, ...), so that a shared machine's load changes hit every
configuration alike; the table gives the median and the range. --cold_cache drops the
dataset's shard files (only those) from the OS page cache before each run
(``posix_fadvise(POSIX_FADV_DONTNEED)``), so that reads come from the disk.

Columns: episodes read (of the split), shard files (of the whole set), workers, windows/s
(training examples of T frames delivered; in steady state one JPEG is decoded per window),
frames/s (= T x windows/s, the frames the model consumes), windows/s per worker, first batches
(seconds to the end of the untimed batches: iterator build, shard opening, first segment).

Examples:
  python benchmarks/data_throughput.py --workers=1,2 --episodes=48
  python benchmarks/data_throughput.py --episodes=1024,8192 --image_size=128x160 \\
      --episodes_per_shard=32 --segment_episodes=64 --split='train[:95%]' --workers=2 \\
      --repeats=3 --no_record --out=data_throughput_dataset_size.md
"""

from __future__ import annotations

import datetime
import os
import platform
import shlex
import statistics
import tempfile
import time

import jax
from absl import flags
from tqdm import tqdm

from robotics_transformer import cli
from robotics_transformer.data import config as config_lib
from robotics_transformer.data import image_ops, pipeline, synthetic
from robotics_transformer.data.sources import EpisodeSource

from records import NOTES, publish

_DEFAULT_IMAGE = (256, 320)
_DEFAULT_SHARD = 16


def _cpu_name() -> str:
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or "unknown CPU"


def dataset_name(episodes: int, min_steps: int, max_steps: int, image_size: tuple[int, int],
                 episodes_per_shard: int) -> str:
  """The cached set's name; sets of the original defaults (256 x 320, 16 per shard) keep the
  name they had before those were flags."""
  name = f"synthetic_fractal_{episodes}x{min_steps}_{max_steps}"
  if tuple(image_size) != _DEFAULT_IMAGE:
    name += f"_{image_size[0]}x{image_size[1]}"
  if episodes_per_shard != _DEFAULT_SHARD:
    name += f"_s{episodes_per_shard}"
  return name


def shard_files(folder: str) -> list[str]:
  """The TFRecord / ArrayRecord shard files of a dataset folder."""
  return sorted(os.path.join(folder, f) for f in os.listdir(folder)
                if ".tfrecord-" in f or ".array_record-" in f)


def drop_from_page_cache(paths: list[str]) -> None:
  """Asks the kernel to drop ``paths`` (only these files) from its page cache, so that the
  next reads come from the disk."""
  for path in paths:
    fd = os.open(path, os.O_RDONLY)
    try:
      os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
      os.close(fd)


def _decode_rate(folder: str, seconds: float = 2.0) -> float:
  """Single-thread JPEG decodes/s of the dataset's frames (no pipeline around it)."""
  with EpisodeSource(folder) as source:
    images = source.read(0, ["steps/observation/image"])["steps/observation/image"]
  count, start = 0, time.perf_counter()
  while time.perf_counter() - start < seconds:
    image_ops.decode_image(images[count % len(images)])
    count += 1
  return count / (time.perf_counter() - start)


def pipeline_config(folder: str, workers: int, args: flags.FlagValues):
  """The data config of one run: the training default's, with the flags' settings."""
  cfg = config_lib.get_config()
  cfg.datasets.fractal.dataset = folder
  cfg.datasets.fractal.train_split = args.split
  cfg.batch_size = args.batch_size
  cfg.num_workers = workers
  cfg.segment_episodes = args.segment_episodes
  cfg.image_height, cfg.image_width = args.image_size
  cfg.crop_augmentation = args.crop
  cfg.photometric.enabled = args.photometric
  return cfg


def _run(folder: str, workers: int, args: flags.FlagValues) -> dict[str, float]:
  """windows/s of the timed batches and seconds to the end of the untimed ones."""
  if args.cold_cache:
    drop_from_page_cache(shard_files(folder))
  cfg = pipeline_config(folder, workers, args)
  start = time.perf_counter()
  with pipeline.make_train_iterator(cfg) as iterator:
    for _ in range(args.warmup_batches):
      jax.block_until_ready(next(iterator))
    first = time.perf_counter() - start
    start = time.perf_counter()
    for _ in tqdm(range(args.batches), desc=f"{workers} workers", leave=False):
      jax.block_until_ready(next(iterator))
    elapsed = time.perf_counter() - start
  return {"windows": args.batches * args.batch_size / elapsed, "first": first}


def define_flags(fv: flags.FlagValues) -> None:
  flags.DEFINE_string("data_dir", os.path.join(tempfile.gettempdir(), "rt1_data_throughput"),
                      "Where the synthetic sets are written (reused if present).",
                      flag_values=fv)
  flags.DEFINE_list("episodes", ["48"], "Synthetic episodes of each dataset (one set per "
                    "value).", flag_values=fv)
  flags.DEFINE_integer("min_steps", 30, "Shortest episode.", lower_bound=1, flag_values=fv)
  flags.DEFINE_integer("max_steps", 50, "Longest episode.", lower_bound=1, flag_values=fv)
  cli.define_image_size("256x320", "Frame size stored and read (HEIGHTxWIDTH; no resize).",
                        fv)
  flags.DEFINE_integer("episodes_per_shard", _DEFAULT_SHARD, "Episodes per TFRecord shard "
                       "file.", lower_bound=1, flag_values=fv)
  flags.DEFINE_string("split", "train", "Split read (a TFDS split string, e.g. "
                      "'train[:95%]').", flag_values=fv)
  flags.DEFINE_list("workers", ["1", "2"], "Worker counts.", flag_values=fv)
  flags.DEFINE_integer("batch_size", 32, "Windows per batch.", lower_bound=1, flag_values=fv)
  flags.DEFINE_integer("batches", 40, "Timed batches per run.", lower_bound=1, flag_values=fv)
  flags.DEFINE_integer("warmup_batches", 5, "Untimed batches first.", lower_bound=0,
                       flag_values=fv)
  flags.DEFINE_integer("segment_episodes", 16, "Episodes shuffled together.", lower_bound=1,
                       flag_values=fv)
  flags.DEFINE_integer("repeats", 1, "Runs of every configuration, interleaved.",
                       lower_bound=1, flag_values=fv)
  flags.DEFINE_bool("cold_cache", False, "Drop the dataset's shard files from the page cache "
                    "before each run.", flag_values=fv)
  flags.DEFINE_bool("crop", False, "Pipeline pad-then-crop on.", flag_values=fv)
  flags.DEFINE_bool("photometric", False, "Photometric jitter on.", flag_values=fv)
  flags.DEFINE_string("out", "", "Also write the record (markdown) here.", flag_values=fv)
  flags.DEFINE_bool("no_record", False, "Do not append the record to WORKSPACE_NOTES.md.",
                    flag_values=fv)


def _row(episodes: int, shards: int, workers: int, runs: list[dict[str, float]],
         frames: int) -> str:
  """One table row: the median windows/s of ``runs`` (and their range if several)."""
  windows = [r["windows"] for r in runs]
  median = statistics.median(windows)
  spread = f" ({min(windows):.0f}-{max(windows):.0f})" if len(windows) > 1 else ""
  first = statistics.median(r["first"] for r in runs)
  return (f"| {episodes} | {shards} | {workers} | {median:.0f}{spread} | {median * frames:.0f} "
          f"| {median / workers:.0f} | {first:.1f} |")


def main(argv=None) -> None:
  args = cli.parse_flags(define_flags, argv, __doc__)
  sizes = [int(n) for n in args.episodes]
  worker_counts = [int(w) for w in args.workers]
  if min(sizes) < 1 or min(worker_counts) < 1:
    cli.usage_error(f"--episodes and --workers: expected positive integers, got {sizes} and "
                    f"{worker_counts}")
  if args.max_steps < args.min_steps:
    cli.usage_error(f"--max_steps: expected >= --min_steps ({args.min_steps}), got "
                    f"{args.max_steps}")
  height, width = args.image_size
  folders = {}
  for n in sizes:
    folders[n] = synthetic.write_synthetic_dataset(
        args.data_dir, dataset_name(n, args.min_steps, args.max_steps, args.image_size,
                                    args.episodes_per_shard),
        num_episodes=n, steps_per_episode=(args.min_steps, args.max_steps),
        image_shape=(height, width, 3), episodes_per_shard=args.episodes_per_shard,
        progress=True, seed=0)
  load_before = os.getloadavg()[0]
  decode_rate = _decode_rate(folders[sizes[0]])
  runs: dict[tuple[int, int], list[dict[str, float]]] = {}
  for _ in range(args.repeats):
    for n in sizes:
      for workers in worker_counts:
        runs.setdefault((n, workers), []).append(_run(folders[n], workers, args))
  load_after = os.getloadavg()[0]

  frames = config_lib.get_config().time_sequence_length
  device = jax.devices()[0]
  header = (f"{datetime.date.today().isoformat()}, {_cpu_name()} ({os.cpu_count()} cores), "
            f"devices: {len(jax.devices())} x {device.device_kind}; batch {args.batch_size} "
            f"windows of {frames} frames at {height} x {width} (JPEG), episodes of "
            f"{args.min_steps}-{args.max_steps} steps, {args.episodes_per_shard} per shard, "
            f"split {args.split!r}, segment_episodes={args.segment_episodes}, "
            f"{args.batches} timed batches after {args.warmup_batches}, "
            f"{args.repeats} interleaved run(s) per row, cold_cache={args.cold_cache}, "
            f"crop={args.crop}, photometric={args.photometric}; 1-min load average "
            f"{load_before:.1f} before, {load_after:.1f} after the runs (shared machine)")
  lines = [
      f"| episodes read | shard files | workers | windows/s | frames/s (x{frames}) | "
      "windows/s per worker | first batches (s) |",
      "| --- | --- | --- | --- | --- | --- | --- |",
  ]
  lines += [_row(len(EpisodeSource(folders[n], args.split)),  # opens no file
                 len(shard_files(folders[n])), w, runs[(n, w)], frames)
            for n in sizes for w in worker_counts]
  lines.append(f"| JPEG decode only, 1 thread | | | {decode_rate:.0f} decodes/s | | | |")
  given = [args[name].serialize() for name in args
           if args[name].present and name not in ("data_dir", "no_record", "out")]
  command = "python benchmarks/data_throughput.py " + " ".join(map(shlex.quote, given))
  record = f"\n#### data_throughput: {header}\n`{command}`\n\n" + "\n".join(lines) + "\n"
  publish(record, out=args.out or None, notes=None if args.no_record else NOTES)


if __name__ == "__main__":
  main()
