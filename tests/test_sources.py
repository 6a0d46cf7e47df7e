"""EpisodeSource: local resolution (no network), episode splits, host shards, parsing, closing
its shard files."""

import os

import numpy as np
import pytest

from open_files import open_files_under, requires_proc_fd
from robotics_transformer.data import sources, synthetic

SHAPE = (8, 10, 3)
KWARGS = dict(num_episodes=7, steps_per_episode=(1, 5), image_shape=SHAPE, seed=3)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  root = tmp_path_factory.mktemp("tfds")
  synthetic.write_synthetic_dataset(root, "toy", episodes_per_shard=3, **KWARGS)
  synthetic.write_synthetic_dataset(root, "toy_ar", episodes_per_shard=3,
                                    file_format="array_record", **KWARGS)
  return str(root)


@pytest.fixture(scope="module")
def episodes():
  return list(synthetic.synthetic_episodes(**KWARGS))


def test_resolve_name_version_and_folder(data_dir):
  folder = os.path.join(data_dir, "toy", "1.0.0")
  assert sources.resolve_dataset_dir("toy:1.0.0", data_dir) == folder
  assert sources.resolve_dataset_dir(folder) == folder


@pytest.mark.parametrize("name, message", [
    ("toy", r"give the version explicitly.*\['1.0.0'\].*'toy:1.0.0'"),
    ("toy:9.9.9", r"version 9.9.9 not found.*\['1.0.0'\]"),
    ("absent:1.0.0", r"'absent' not found.*\['toy', 'toy_ar'\]"),
])
def test_unknown_name_or_version_lists_what_exists(data_dir, name, message):
  with pytest.raises(sources.DatasetNotFoundError, match=message):
    sources.resolve_dataset_dir(name, data_dir)


def test_folder_without_info_points_at_version(data_dir):
  with pytest.raises(sources.DatasetNotFoundError, match="1.0.0"):
    sources.resolve_dataset_dir(os.path.join(data_dir, "toy"))


def test_parsed_episodes_equal_written_arrays(data_dir, episodes):
  source = sources.EpisodeSource("toy:1.0.0", "train", data_dir=data_dir)
  assert len(source) == len(episodes)
  for i, expected in enumerate(episodes):
    raw = source.read(i)
    num_steps = len(expected["reward"])
    for key, value in expected["action"].items():
      np.testing.assert_array_equal(raw[f"steps/action/{key}"], value)
    np.testing.assert_array_equal(raw["steps/observation/natural_language_embedding"],
                                  expected["observation"]["natural_language_embedding"])
    assert raw["steps/is_last"].tolist() == [t == num_steps - 1 for t in range(num_steps)]
    assert len(raw["steps/observation/image"]) == num_steps
    assert raw["steps/observation/image"][0][:2] == b"\xff\xd8"  # still JPEG bytes
    assert raw["aspects/success"].shape == () and not raw["aspects/success"]


def test_array_record_reads_the_same(data_dir):
  tfrecord = sources.EpisodeSource("toy:1.0.0", data_dir=data_dir)
  array_record = sources.EpisodeSource("toy_ar:1.0.0", data_dir=data_dir)
  for i in range(len(tfrecord)):
    a, b = tfrecord.read(i, ["steps/action/world_vector"]), array_record.read(
        i, ["steps/action/world_vector"])
    np.testing.assert_array_equal(a["steps/action/world_vector"],
                                  b["steps/action/world_vector"])


@requires_proc_fd
@pytest.mark.parametrize("file_format", ["tfrecord", "array_record"])
def test_close_releases_every_shard_file_and_reads_reopen(tmp_path, file_format):
  # A set of its own: sources of the other tests may still hold the shared sets' files.
  folder = synthetic.write_synthetic_dataset(tmp_path, "toy", episodes_per_shard=3,
                                             file_format=file_format, **KWARGS)
  shard_files = sorted(os.path.join(os.path.realpath(folder), f) for f in os.listdir(folder)
                       if "-train." in f)
  assert len(shard_files) == 3  # 7 episodes, 3 per shard
  with sources.EpisodeSource(folder) as source:
    first = source.read(0)
    assert open_files_under(folder) == shard_files[:1]  # opened on first read, kept open
    for i in range(len(source)):
      source.read(i)
    assert open_files_under(folder) == shard_files
    source.close()
    assert open_files_under(folder) == []
    again = source.read(0)  # a read after close opens the shard again
    assert open_files_under(folder) == shard_files[:1]
    assert again["steps/observation/image"] == first["steps/observation/image"]
  assert open_files_under(folder) == []  # the context manager closes


def test_split_slices_are_disjoint_episodes(data_dir, episodes):
  train = sources.EpisodeSource("toy:1.0.0", "train[:70%]", data_dir=data_dir)
  val = sources.EpisodeSource("toy:1.0.0", "train[70%:]", data_dir=data_dir)
  assert len(train) + len(val) == len(episodes)
  assert [ref.index for ref in val.episodes] == list(range(len(train), len(episodes)))
  first_val = val.read(0, ["steps/action/world_vector"])["steps/action/world_vector"]
  np.testing.assert_array_equal(first_val, episodes[len(train)]["action"]["world_vector"])


def test_hosts_read_disjoint_shares(data_dir):
  shares = [sources.EpisodeSource("toy:1.0.0", data_dir=data_dir, process_index=p,
                                  process_count=3) for p in range(3)]
  ids = [[ref.index for ref in s.episodes] for s in shares]
  assert sorted(sum(ids, [])) == list(range(7))
  assert ids[1] == [1, 4]


def test_bad_split_and_truncated_file(data_dir, tmp_path):
  with pytest.raises(ValueError, match="bad split 'test'"):
    sources.EpisodeSource("toy:1.0.0", "test", data_dir=data_dir)
  root = tmp_path / "copy"
  folder = synthetic.write_synthetic_dataset(root, "toy", num_episodes=2, steps_per_episode=2,
                                             image_shape=SHAPE)
  shard = os.path.join(folder, "toy-train.tfrecord-00000")
  with open(shard, "r+b") as f:
    f.truncate(os.path.getsize(shard) - 10)
  source = sources.EpisodeSource(folder)
  with pytest.raises(IOError, match="toy-train.tfrecord-00000"):
    source.read(0)


def test_leaf_features_describe_the_schema(data_dir):
  source = sources.EpisodeSource("toy:1.0.0", data_dir=data_dir)
  image = source.leaves["steps/observation/image"]
  assert (image.kind, image.shape, image.per_step) == ("image", SHAPE, True)
  assert source.leaves["steps/action/terminate_episode"].dtype == np.int32
  assert not source.leaves["attributes/env"].per_step


def test_reads_a_dataset_written_by_tfds_itself(tmp_path, episodes):
  """TFDS's own writer (SequentialWriter: TF image encoders, tf.io.TFRecordWriter) as the
  reference layout and framing; the reader checks TensorFlow's CRCs on the way."""
  pytest.importorskip("tensorflow", reason="TFDS's own writer needs the 'tf' extra")
  import tensorflow_datasets as tfds  # pylint: disable=g-import-not-at-top
  from robotics_transformer.data import fractal_schema, image_ops, rlds_writer
  folder = os.path.join(tmp_path, "tfds_written", "1.0.0")
  os.makedirs(folder)
  info = tfds.core.DatasetInfo(
      builder=tfds.core.DatasetIdentity(name="tfds_written", version=tfds.core.Version("1.0.0"),
                                        data_dir=folder, module_name=__name__),
      features=fractal_schema.fractal_features(SHAPE, "png"))
  writer = tfds.core.SequentialWriter(info, max_examples_per_shard=3)
  writer.initialize_splits(["train"])
  for steps in episodes:
    example = {"steps": rlds_writer.validate_episode_steps(steps, SHAPE),
               **rlds_writer.default_episode_metadata()}
    writer.add_examples({"train": [example]})
  writer.close_all()
  source = sources.EpisodeSource(folder)
  assert len(source) == len(episodes)
  for i, expected in enumerate(episodes):
    raw = source.read(i)
    for key, value in expected["action"].items():
      np.testing.assert_array_equal(raw[f"steps/action/{key}"], value)
    np.testing.assert_array_equal(
        np.stack([image_ops.decode_image(b) for b in raw["steps/observation/image"]]),
        expected["observation"]["image"])  # png: lossless


def _copy_dataset(tmp_path, version="1.0.0"):
  return synthetic.write_synthetic_dataset(tmp_path / "tfds", "toy", num_episodes=2,
                                           steps_per_episode=2, image_shape=SHAPE,
                                           version=version)


def test_features_json_cannot_import_a_module(tmp_path, monkeypatch):
  # TFDS imports the module named by a feature's class name to find the class: a dataset
  # could run any module on the path. Only TFDS's own feature classes are accepted.
  folder = _copy_dataset(tmp_path)
  marker = tmp_path / "imported"
  (tmp_path / "evil_features.py").write_text(
      f"open({str(marker)!r}, 'w').write('ran')\n")
  monkeypatch.syspath_prepend(str(tmp_path))
  path = os.path.join(folder, "features.json")
  text = open(path).read()
  cls = "tensorflow_datasets.core.features.image_feature.Image"
  assert cls in text
  open(path, "w").write(text.replace(cls, "evil_features.Image", 1))
  with pytest.raises(ValueError, match=r"features.json.*'evil_features.Image'.*not one of "
                                       r"TensorFlow Datasets' own feature classes"):
    sources.EpisodeSource(folder)
  assert not marker.exists()


def test_dataset_info_version_must_match_its_folder(tmp_path):
  folder = _copy_dataset(tmp_path)
  moved = os.path.join(os.path.dirname(folder), "2.0.0")
  os.rename(folder, moved)
  with pytest.raises(ValueError, match=r"2.0.0/dataset_info.json: version '1.0.0' differs "
                                       r"from its folder's name '2.0.0'"):
    sources.EpisodeSource(moved)


@pytest.mark.parametrize("name, message", [
    ("toy:9.9.9", r"version 9.9.9 not found in .*/toy'"),
    ("toy:1.0", r"neither a dataset folder \(no .*/toy:1.0/dataset_info.json\) nor "
                r"'name:version'"),
])
def test_errors_name_the_folder_looked_in(data_dir, name, message):
  with pytest.raises(sources.DatasetNotFoundError, match=message):
    sources.resolve_dataset_dir(name, data_dir)
