"""The embedded default's demo set: generated once, then reused from the cache; a different
setting makes a different dataset; the config is redirected to it (synthetic source: the
simulator's collector is exercised by the simulator's own tests)."""

import os

import pytest

from robotics_transformer.configs import training
from robotics_transformer.data import sources
from robotics_transformer.experiments import demo_data
from robotics_transformer.train_lib import loop


def demo_config(cache_dir):
  config = training.get_config("tiny")
  config.demo_data.source = "synthetic"
  config.demo_data.cache_dir = str(cache_dir)
  config.demo_data.num_episodes = 4
  config.demo_data.steps_per_episode = 3
  config.data.image_height, config.data.image_width = 8, 10
  return config


def test_generated_once_then_cached(tmp_path):
  config = demo_config(tmp_path)
  first = demo_data.with_demo_dataset(config)
  folder = first.data.datasets.demo.dataset
  assert list(first.data.datasets) == ["demo"] and os.path.isdir(folder)
  assert len(sources.EpisodeSource(folder, "train")) == 4
  assert "fractal" in config.data.datasets  # the input config is not modified
  loop.check_demo_data_prepared(first)      # the loop accepts the prepared config
  marker = os.path.join(tmp_path, demo_data.demo_dataset_name(config), demo_data.COMPLETE_MARKER)
  stamp = os.stat(marker).st_mtime_ns
  again = demo_data.with_demo_dataset(config)
  assert again.data.datasets.demo.dataset == folder and os.stat(marker).st_mtime_ns == stamp
  other = demo_config(tmp_path)
  other.demo_data.num_episodes = 5
  assert demo_data.demo_dataset_name(other) != demo_data.demo_dataset_name(config)


def test_unknown_source(tmp_path):
  config = demo_config(tmp_path)
  config.demo_data.source = "video"
  with pytest.raises(ValueError, match="demo_data.source"):
    demo_data.with_demo_dataset(config)
