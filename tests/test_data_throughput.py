"""benchmarks/data_throughput.py: one row per (dataset size, workers) with the episodes and shard
files of each set as TFDS counts them, interleaved repeats summarised as median and range, the
cached sets' names, and flag errors before any work."""

import os
import re

import pytest
import tensorflow_datasets as tfds

from benchmark_loading import benchmark_module


@pytest.fixture(scope="module")
def dt():
  with benchmark_module("data_throughput") as module:
    yield module


def test_cached_set_names_keep_the_original_defaults(dt):
  # The names the script used before image size and shard size were flags.
  assert dt.dataset_name(48, 30, 50, (256, 320), 16) == "synthetic_fractal_48x30_50"
  assert (dt.dataset_name(1024, 30, 40, (128, 160), 32)
          == "synthetic_fractal_1024x30_40_128x160_s32")


def test_one_row_per_size_and_workers_with_tfds_counts(dt, tmp_path):
  out = tmp_path / "record.md"
  dt.main([f"--data_dir={tmp_path}", "--episodes=4,8", "--min_steps=6", "--max_steps=8",
           "--image_size=16x20", "--episodes_per_shard=3", "--split=train[:75%]",
           "--workers=1", "--batch_size=4", "--batches=2", "--warmup_batches=1",
           "--segment_episodes=2", "--repeats=2", "--cold_cache", "--no_record",
           f"--out={out}"])
  record = out.read_text()
  rows = re.findall(r"^\| (\d+) \| (\d+) \| (\d+) \| (\d+) \((\d+)-(\d+)\) \|", record, re.M)
  assert len(rows) == 2, record
  for n, row in zip((4, 8), rows):
    folder = os.path.join(tmp_path, dt.dataset_name(n, 6, 8, (16, 20), 3), "1.0.0")
    info = tfds.builder_from_directory(folder).info
    episodes_read, shard_files, workers, median, low, high = map(int, row)
    assert episodes_read == info.splits["train[:75%]"].num_examples  # TFDS's own slicing
    assert shard_files == -(-n // 3) == info.splits["train"].num_shards
    assert workers == 1 and 0 < low <= median <= high
  assert "2 interleaved run(s) per row, cold_cache=True" in record
  assert "'--split=train[:75%]'" in record  # the command, as a shell takes it


def test_bad_sizes_stop_before_any_work(dt, tmp_path):
  with pytest.raises(SystemExit) as exit_info:
    dt.main([f"--data_dir={tmp_path}", "--episodes=4,0", "--no_record"])
  assert exit_info.value.code != 0 and not os.listdir(tmp_path)
