"""The data ConfigDict: defaults from the paper/original, overridable fields."""

import ml_collections

from robotics_transformer.data import config


def test_defaults():
  cfg = config.get_config()
  assert cfg.time_sequence_length == 6  # RT-1's history length
  assert (cfg.image_height, cfg.image_width) == (256, 320)  # released model input
  assert cfg.datasets.fractal.dataset == "fractal20220817_data:0.1.0"  # versioned: offline
  assert not cfg.crop_augmentation  # the network crops itself in training mode
  assert cfg.episode_start_padding == "zeros"
  assert cfg.eval_num_batches is None


def test_dataset_config_and_overrides():
  cfg = config.get_config()
  cfg.datasets.kuka = config.dataset_config("kuka:0.1.0", adapter="kuka", weight=0.5)
  cfg.datasets.kuka.key_map.image = "steps/observation/image"
  cfg.datasets.kuka.relabel_instruction = "pick anything"
  cfg.eval_num_batches = 4
  assert cfg.datasets.kuka.weight == 0.5 and cfg.datasets.kuka.data_dir is None
  embedded = ml_collections.ConfigDict({"data": cfg})
  assert embedded.data.datasets.kuka.key_map.image == "steps/observation/image"


def test_importing_the_data_config_does_not_load_tfds():
  import subprocess
  import sys
  code = ("import sys; import robotics_transformer.data.config; "
          "print('tensorflow_datasets' in sys.modules)")
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
  assert out.stdout.strip() == "False"


def test_fractal_name_and_version_are_tfds_catalogs():
  # The dataset the default config names is TFDS's catalogued fractal builder (its name and
  # version), where TFDS is installed.
  import pytest
  tfds = pytest.importorskip("tensorflow_datasets")
  builder = tfds.builder_cls("fractal20220817_data")
  name, version = config.get_config().datasets.fractal.dataset.split(":")
  assert (builder.name, str(builder.VERSION)) == (name, version)
