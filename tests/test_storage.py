"""Remote datasets through etils.epath, offline: a fake ``gs://`` bucket serving a local folder.

The bucket is an fsspec filesystem registered for the ``gs``/``gcs`` protocols (what epath
asks fsspec for without TensorFlow, or with ``EPATH_USE_TF=false``), whose files are fsspec
buffered files fetching byte ranges from local disk, as gcsfs fetches HTTP ranges. It runs in
a subprocess because epath picks its backend once per process.
"""

import concurrent.futures
import os
import pickle
import subprocess
import sys

import fsspec
import numpy as np
import pytest
from fsspec.spec import AbstractBufferedFile

from robotics_transformer.data import adapters, rlds_writer, storage, synthetic, tfrecord, validation
from robotics_transformer.data.sources import EpisodeSource

SHAPE = (8, 10, 3)
KWARGS = dict(num_episodes=7, steps_per_episode=(1, 5), image_shape=SHAPE, seed=5)
BUCKET = "gs://bucket/tfds"


class LocalBucket(fsspec.AbstractFileSystem):
  """Read-only ``gs://<path>`` served from ``<root>/<path>``; logs every read call."""

  protocol = ("gs", "gcs")
  root = ""
  reads: list = []  # (file, position, size) of every read() on an opened file

  def __init__(self, *args, finalize_on_close=False, **kwargs):
    super().__init__(*args, **kwargs)

  def _local(self, path):
    return os.path.join(self.root, self._strip_protocol(path))

  def info(self, path, **kwargs):
    local, name = self._local(path), self._strip_protocol(path)
    if not os.path.exists(local):
      raise FileNotFoundError(path)
    if os.path.isdir(local):
      return {"name": name, "size": 0, "type": "directory"}
    return {"name": name, "size": os.path.getsize(local), "type": "file"}

  def ls(self, path, detail=True, **kwargs):
    base = self._strip_protocol(path).rstrip("/")
    infos = [self.info(f"{base}/{n}") for n in sorted(os.listdir(self._local(path)))]
    return infos if detail else [i["name"] for i in infos]

  def _open(self, path, mode="rb", block_size=None, autocommit=True, cache_options=None,
            **kwargs):
    if mode != "rb":
      raise PermissionError(f"{path}: read-only")
    return _RangeFile(self, path, mode, block_size or "default", cache_options=cache_options)


class _RangeFile(AbstractBufferedFile):

  def read(self, length=-1):
    LocalBucket.reads.append((os.path.basename(self.path), self.loc, length))
    return super().read(length)

  def _fetch_range(self, start, end):
    with open(self.fs._local(self.path), "rb") as f:
      f.seek(start)
      return f.read(end - start)


def _episodes(source):
  return [source.read(i) for i in range(len(source))]


def read_remote(root: str, out: str) -> None:
  """In a fresh process: reads the bucket's datasets through epath, pickles what it read."""
  LocalBucket.root = root
  fsspec.register_implementation("gs", LocalBucket, clobber=True)
  fsspec.register_implementation("gcs", LocalBucket, clobber=True)
  source = EpisodeSource("toy:1.0.0", "train", data_dir=BUCKET)
  episodes = _episodes(source)
  before = len(LocalBucket.reads)
  again = source.read(5)  # its shard is indexed: one read call, the record
  last_read = LocalBucket.reads[before:]
  with concurrent.futures.ThreadPoolExecutor(2) as pool:
    report = validation.validate_source(EpisodeSource(f"{BUCKET}/toy/1.0.0"),
                                        adapters.FRACTAL_ADAPTER, pool)
  errors = {}
  for name, call in [("array_record", lambda: EpisodeSource("toy_ar:1.0.0", data_dir=BUCKET)),
                     ("missing", lambda: EpisodeSource("absent:1.0.0", data_dir=BUCKET))]:
    try:
      call()
    except (ValueError, FileNotFoundError) as e:
      errors[name] = str(e)
  with open(out, "wb") as f:
    pickle.dump({"dataset_dir": source.dataset_dir, "episodes": episodes, "again": again,
                 "last_read": last_read, "steps": report.steps, "invalid": report.invalid,
                 "errors": errors, "describe": source.describe(5)}, f)


@pytest.fixture(scope="module")
def remote(tmp_path_factory):
  """(local data_dir, what the subprocess read through gs://bucket/tfds)."""
  root = tmp_path_factory.mktemp("bucket_root")
  data_dir = os.path.join(root, "bucket", "tfds")
  synthetic.write_synthetic_dataset(data_dir, "toy", episodes_per_shard=3, **KWARGS)
  synthetic.write_synthetic_dataset(data_dir, "toy_ar", episodes_per_shard=3,
                                    file_format="array_record", **KWARGS)
  out = os.path.join(root, "read.pkl")
  code = (f"import sys; sys.path.insert(0, {os.path.dirname(__file__)!r}); import test_storage; "
          f"test_storage.read_remote({str(root)!r}, {out!r})")
  subprocess.run([sys.executable, "-c", code], check=True, timeout=300,
                 env={**os.environ, "EPATH_USE_TF": "false"})
  with open(out, "rb") as f:
    return data_dir, pickle.load(f)


def test_remote_episodes_equal_local_and_written(remote):
  data_dir, read = remote
  local = _episodes(EpisodeSource("toy:1.0.0", "train", data_dir=data_dir))
  written = list(synthetic.synthetic_episodes(**KWARGS))
  assert read["dataset_dir"] == f"{BUCKET}/toy/1.0.0"
  assert len(read["episodes"]) == len(local) == len(written) == 7
  for theirs, ours, expected in zip(read["episodes"], local, written):
    assert sorted(theirs) == sorted(ours)
    for key, value in ours.items():
      if isinstance(value, np.ndarray):
        assert theirs[key].dtype == value.dtype
        np.testing.assert_array_equal(theirs[key], value)
      else:
        assert theirs[key] == value  # encoded images, instructions: the same bytes
    for key, value in expected["action"].items():
      np.testing.assert_array_equal(theirs[f"steps/action/{key}"], value)
    assert len(theirs["steps/observation/image"]) == len(expected["reward"])


def test_remote_record_read_is_one_seek_and_read(remote):
  data_dir, read = remote
  folder = os.path.join(data_dir, "toy", "1.0.0")
  shard = sorted(f for f in os.listdir(folder) if ".tfrecord-" in f)[1]  # episodes 3, 4, 5
  records = tfrecord.read_tfrecord(os.path.join(folder, shard))
  # Episode 5 is record 2 of the shard: after two records of 12 + length + 4 bytes, its
  # 12-byte header, then its data and 4-byte CRC.
  offset = sum(12 + len(r) + 4 for r in records[:2]) + 12
  assert read["last_read"] == [(shard, offset, len(records[2]) + 4)]
  assert "record 2 of" in read["describe"] and shard in read["describe"]


def test_remote_validation_pass_matches_local(remote):
  data_dir, read = remote
  with concurrent.futures.ThreadPoolExecutor(2) as pool:
    local = validation.validate_source(EpisodeSource("toy:1.0.0", data_dir=data_dir),
                                       adapters.FRACTAL_ADAPTER, pool)
  assert read["invalid"] == local.invalid == ()
  assert read["steps"] == local.steps == sum(
      len(e["reward"]) for e in synthetic.synthetic_episodes(**KWARGS))


def test_remote_array_record_and_missing_names_are_refused(remote):
  _, read = remote
  assert f"{BUCKET}/toy_ar/1.0.0" in read["errors"]["array_record"]
  assert "ArrayRecordReader" in read["errors"]["array_record"]
  assert "'absent' not found" in read["errors"]["missing"]
  assert "['toy', 'toy_ar']" in read["errors"]["missing"]


@pytest.mark.parametrize("path, remote", [("gs://b/x", True), ("s3://b/x", True),
                                          ("hf://datasets/x", True), ("/data/tfds", False),
                                          ("relative/dir", False), ("toy:1.0.0", False)])
def test_is_remote(path, remote):
  assert storage.is_remote(path) is remote


@pytest.mark.parametrize("path", ["memory://bucket/x", "http://host/x", "file:///tmp/x"])
def test_other_url_schemes_are_refused_by_name(path):
  with pytest.raises(ValueError, match=f"{path}: URL scheme '{path.split(':')[0]}://'"):
    EpisodeSource(path)


def test_writing_to_remote_storage_is_refused_before_any_file(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  with pytest.raises(ValueError, match=r"data_dir 'gs://bucket/tfds': writing to remote"):
    rlds_writer.FractalRLDSWriter("gs://bucket/tfds", "toy", image_shape=SHAPE)
  with pytest.raises(ValueError, match=r"TFRecord file 'gs://bucket/x.tfrecord'"):
    tfrecord.write_tfrecord("gs://bucket/x.tfrecord", [b"record"])
  assert os.listdir(tmp_path) == []


def test_exclusive_refuses_a_second_holder_in_one_process_and_lets_go_on_error(tmp_path):
  lock = tmp_path / "sub" / "x.lock"
  with pytest.raises(ZeroDivisionError):
    with storage.exclusive(lock, "the test folder"):
      with pytest.raises(RuntimeError, match=r"the test folder: this process already holds"):
        with storage.exclusive(lock, "the test folder"):
          pass
      1 / 0
  # Released by the error: another process can take it without waiting.
  taken = subprocess.run(
      [sys.executable, "-c", "import fcntl, sys; f = open(sys.argv[1], 'a'); "
       "fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)", str(lock)], timeout=60)
  assert taken.returncode == 0
  with storage.exclusive(lock, "the test folder"):
    pass
