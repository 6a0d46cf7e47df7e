"""The validation pass before training: every episode read once, each kind of bad episode
(a NaN action, an action beyond the spec's bounds, a flipped byte inside a record) reported
with its episode, the others counted; the pipeline's raise / skip policies; no shard file left
open after the pass."""

import concurrent.futures
import logging
import os

import numpy as np
import pytest

from open_files import open_files_under, requires_proc_fd
from robotics_transformer.data import adapters, config as config_lib, pipeline, synthetic
from robotics_transformer.data import tfrecord, validation
from robotics_transformer.data.sources import EpisodeSource

SHAPE = (8, 10, 3)
LENGTHS = (3, 4, 5, 2, 6)


@pytest.fixture(scope="module")
def bad_folder(tmp_path_factory):
  """Episodes 1 (NaN action), 2 (world_vector 1e30) and 3 (a flipped byte) are bad."""
  rng = np.random.default_rng(0)
  episodes = [synthetic.synthetic_episode(rng, n, SHAPE) for n in LENGTHS]
  episodes[1]["action"]["rotation_delta"][2, 0] = np.nan
  episodes[2]["action"]["world_vector"][0, 1] = 1e30
  folder = synthetic.write_unvalidated_dataset(tmp_path_factory.mktemp("bad"), "bad", episodes,
                                               SHAPE)
  (shard,) = [f for f in os.listdir(folder) if ".tfrecord" in f]
  path = os.path.join(folder, shard)
  fd = os.open(path, os.O_RDONLY)
  offset, length = tfrecord.index_tfrecord(fd, path)[3]
  os.close(fd)
  with open(path, "r+b") as f:  # one bit of episode 3's data, its header intact
    f.seek(offset + length // 2)
    byte = f.read(1)
    f.seek(offset + length // 2)
    f.write(bytes([byte[0] ^ 0x10]))
  return folder


def test_every_bad_episode_is_reported_with_its_place(bad_folder):
  source = EpisodeSource(bad_folder, "train")
  with concurrent.futures.ThreadPoolExecutor(2) as pool:
    report = validation.validate_source(source, adapters.FRACTAL_ADAPTER, pool)
  assert (report.dataset, report.split, report.episodes, report.filtered) == (
      "bad", "train", 5, 0)
  assert report.steps == LENGTHS[0] + LENGTHS[4]  # the two valid episodes
  assert len(report.invalid) == 3
  nan, bound, crc = report.invalid
  assert "episode 1 of split 'train'" in nan and "rotation_delta" in nan and "nan" in nan
  assert "episode 2 of split 'train'" in bound and "expected values in [-1, 1]" in bound
  assert "corrupt record 3" in crc and "data CRC" in crc
  assert "5 episodes (9 steps)" in report.summary() and "3 invalid" in report.summary()


def _config(folder, invalid="raise"):
  cfg = config_lib.get_config()
  cfg.datasets.fractal.dataset = folder
  cfg.datasets.fractal.train_split = "train[:60%]"
  cfg.datasets.fractal.eval_split = "train[60%:]"
  cfg.num_workers = 2
  cfg.invalid_episodes = invalid
  return cfg


def test_pipeline_raises_once_for_all_invalid_episodes(bad_folder):
  with pytest.raises(adapters.EpisodeError,
                     match=r"(?s)3 invalid episode\(s\) found before training:.*episode 1 .*"
                           r"episode 2 .*corrupt record 3.*data.invalid_episodes='skip'"):
    pipeline.validate_data(_config(bad_folder))
  # Only the train split (episodes 0-2): episodes 1 and 2.
  with pytest.raises(adapters.EpisodeError, match=r"^2 invalid episode\(s\)"):
    pipeline.validate_data(_config(bad_folder), ("train",))


def test_pipeline_skip_logs_and_returns_the_reports(bad_folder, caplog):
  with caplog.at_level(logging.WARNING):
    reports = pipeline.validate_data(_config(bad_folder, invalid="skip"))
  assert [(r.split, r.episodes, len(r.invalid)) for r in reports] == [
      ("train[:60%]", 3, 2), ("train[60%:]", 2, 1)]
  assert "3 episodes will be skipped" in caplog.text


def test_each_host_checks_the_episodes_of_its_data_shards(bad_folder):
  """num_shards=4 on 2 processes: shard k holds episodes i % 4 == k, process 0 reads shards
  {0, 1} = episodes {0, 1, 4}, process 1 shards {2, 3} = episodes {2, 3} (not i % 2). So
  process 0 meets the NaN episode (1) and process 1 the out-of-bounds (2) and corrupt (3) ones."""
  cfg = _config(bad_folder, invalid="skip")
  cfg.datasets.fractal.train_split = "train"
  cfg.num_shards = 4
  first = pipeline.validate_data(cfg, ("train",), process_index=0, process_count=2)
  second = pipeline.validate_data(cfg, ("train",), process_index=1, process_count=2)
  assert sum(r.episodes for r in first) == 3 and sum(r.episodes for r in second) == 2
  (nan,) = [m for r in first for m in r.invalid]
  assert "rotation_delta" in nan and "nan" in nan
  bound, crc = [m for r in second for m in r.invalid]
  assert "expected values in [-1, 1]" in bound and "data CRC" in crc


def test_clipped_bounds_leave_only_the_nan_and_the_crc(bad_folder):
  cfg = _config(bad_folder, invalid="skip")
  cfg.action_bounds = "clip"
  reports = pipeline.validate_data(cfg)
  assert sum(len(r.invalid) for r in reports) == 2


@requires_proc_fd
def test_the_pass_leaves_no_shard_file_open(tmp_path):
  # Every source of the pass opened each shard it read; training opens its own afterwards.
  folder = synthetic.write_synthetic_dataset(tmp_path, "toy", num_episodes=7,
                                             episodes_per_shard=3, steps_per_episode=(2, 4),
                                             image_shape=SHAPE, seed=1)
  reports = pipeline.validate_data(_config(folder))  # train and eval splits: 7 episodes
  assert sum(r.episodes for r in reports) == 7 and not any(r.invalid for r in reports)
  assert open_files_under(folder) == []
