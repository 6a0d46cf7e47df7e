"""Random-access reading of RLDS episodes from a TFDS dataset folder (local or remote).

A dataset is named either by its folder (``.../fractal20220817_data/0.1.0``, the folder holding
``dataset_info.json``) or by ``"name:version"`` plus a ``data_dir`` (``<data_dir>/<name>/<version>``).
Either may be a remote URL (``gs://...``, :mod:`robotics_transformer.data.storage`); nothing
goes to the network for a local path.
A name without a version is rejected with the versions found locally (``tfds.load`` would try
the network for it). The folder is opened with ``tfds.builder_from_directory`` once its
``features.json`` names only TFDS's own feature classes (TFDS would import any module a class
name names) and checked against its folder's version name; a split string
(``"train"``, ``"train[:95%]"``, ``"train[95%:]"``, ...) is turned into a list of episodes with
TFDS's own split slicing, so train/validation splits are by episode.

Episodes are read by index (random access): TFRecord shards are indexed once by scanning the
record headers (:mod:`robotics_transformer.data.tfrecord`; header CRCs checked then, a record's
data CRC when it is read), ArrayRecord shards through ``ArrayRecordReader``. A shard's file is
opened on its first read and stays open until :meth:`EpisodeSource.close`. A record is parsed
with TFDS's copy of the ``tf.train.Example`` protobuf (``tensorflow_datasets.proto``; no
TensorFlow needed) straight into numpy: one flat dict per episode, keyed by the
feature path (``"steps/observation/image"``, ``"steps/action/world_vector"``,
``"success"``, ...). Step features get a leading T; image and text features stay encoded bytes
(images are decoded later, once per frame).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import tensorflow_datasets as tfds
from tensorflow_datasets.core.utils.lazy_imports_utils import array_record_module
from tensorflow_datasets.proto import tf_example_pb2

from robotics_transformer.data import storage, tfrecord

STEPS = "steps"


class DatasetNotFoundError(FileNotFoundError):
  """A dataset name, version or folder that is not on local disk."""


# TFDS imports the module a feature's class name names (``FeatureConnector.cls_from_name``): a
# crafted features.json could run any module on the path. Only TFDS's own classes are accepted.
FEATURE_CLASS_PREFIX = "tensorflow_datasets.core.features."
_VERSION_RE = re.compile(r"[0-9]+\.[0-9]+\.[0-9]+")


def _feature_class_names(value: Any) -> set[str]:
  """Class names in a features.json tree (``pythonClassName`` of the proto form, ``type`` of
  the legacy ``{"type", "content"}`` form)."""
  names = set()
  if isinstance(value, Mapping):
    for key, child in value.items():
      if isinstance(child, str) and (key == "pythonClassName" or (
          key == "type" and "content" in value)):
        names.add(child)
      else:
        names |= _feature_class_names(child)
  elif isinstance(value, list):
    for child in value:
      names |= _feature_class_names(child)
  return names


def check_feature_classes(dataset_dir: str) -> None:
  """Raises ValueError when ``dataset_dir/features.json`` names a feature class outside
  TensorFlow Datasets' own (``FEATURE_CLASS_PREFIX``); call before TFDS reads the folder."""
  path = os.path.join(dataset_dir, "features.json")
  if not storage.is_file(path):
    return
  try:
    data = json.loads(storage.read_text(path))
  except json.JSONDecodeError as e:
    raise ValueError(f"{path} is not valid JSON: {e}") from None
  bad = sorted(n for n in _feature_class_names(data) if not n.startswith(FEATURE_CLASS_PREFIX))
  if bad:
    raise ValueError(f"{path}: feature class(es) {bad} are not one of TensorFlow Datasets' own "
                     f"feature classes ({FEATURE_CLASS_PREFIX}*); a dataset may not name code "
                     "to import")


def check_version(dataset_dir: str, version: str) -> None:
  """Raises ValueError when a folder named like a version (x.y.z) holds another version."""
  folder = os.path.basename(os.path.normpath(dataset_dir))
  if _VERSION_RE.fullmatch(folder) and folder != version:
    raise ValueError(f"{os.path.join(dataset_dir, 'dataset_info.json')}: version {version!r} "
                     f"differs from its folder's name {folder!r} (a copied or renamed dataset?)")


def _local_versions(name_dir: str) -> list[str]:
  if not storage.is_dir(name_dir):
    return []
  return sorted(v for v in storage.listdir(name_dir)
                if storage.is_file(os.path.join(name_dir, v, "dataset_info.json")))


def _local_names(data_dir: str) -> list[str]:
  if not storage.is_dir(data_dir):
    return []
  return sorted(n for n in storage.listdir(data_dir)
                if _local_versions(os.path.join(data_dir, n)))


def resolve_dataset_dir(dataset: str, data_dir: str | None = None) -> str:
  """Returns the folder of ``dataset`` (a folder, or "name:version" under ``data_dir``), absolute
  if local; either may be a remote URL (:mod:`robotics_transformer.data.storage`).

  Raises:
    DatasetNotFoundError: with the names / versions that do exist there.
    ValueError: a URL scheme that is not supported.
  """
  for path in (dataset, data_dir):  # name an unsupported URL as given
    if path is not None:
      storage.is_remote(path)
  if storage.is_file(os.path.join(dataset, "dataset_info.json")):
    return storage.absolute(dataset)
  if storage.is_dir(dataset):
    versions = _local_versions(dataset)
    raise DatasetNotFoundError(
        f"dataset {dataset!r}: no dataset_info.json in this folder; versions found in it: "
        f"{versions} (point at '{os.path.join(dataset, versions[-1])}')" if versions else
        f"dataset {dataset!r}: no dataset_info.json in this folder")
  match = re.fullmatch(r"([a-zA-Z0-9_]+)(?::([0-9]+\.[0-9]+\.[0-9]+))?", dataset)
  if match is None:
    raise DatasetNotFoundError(
        f"dataset {dataset!r}: neither a dataset folder (no "
        f"{os.path.join(storage.absolute(dataset), 'dataset_info.json')}) nor 'name:version' "
        "with a version x.y.z")
  name, version = match.groups()
  if data_dir is None:
    raise DatasetNotFoundError(
        f"dataset {dataset!r}: a TFDS name needs data_dir (the folder holding '{name}/')")
  versions = _local_versions(os.path.join(data_dir, name))
  if not versions:
    raise DatasetNotFoundError(
        f"dataset {dataset!r}: '{name}' not found in data_dir {data_dir!r}; datasets there: "
        f"{_local_names(data_dir)}")
  if version is None:
    raise DatasetNotFoundError(
        f"dataset {dataset!r}: give the version explicitly (a name without version would make "
        f"TFDS go to the network); versions in {data_dir!r}: {versions}, e.g. "
        f"'{name}:{versions[-1]}'")
  if version not in versions:
    raise DatasetNotFoundError(
        f"dataset {dataset!r}: version {version} not found in "
        f"{os.path.join(storage.absolute(data_dir), name)!r}; versions there: {versions}")
  return os.path.join(storage.absolute(data_dir), name, version)


@dataclasses.dataclass(frozen=True)
class LeafFeature:
  """One leaf of a dataset's features: its flat path, per-step shape, dtype and encoding."""

  path: str
  shape: tuple[int | None, ...]  # None: a dimension that varies (e.g. image sizes)
  dtype: np.dtype
  kind: str  # "tensor", "image" (encoded bytes) or "text" (bytes)
  per_step: bool

  def __post_init__(self):
    object.__setattr__(self, "shape", tuple(None if d is None else int(d) for d in self.shape))
    object.__setattr__(self, "dtype", np.dtype(self.dtype))


def leaf_features(features: tfds.features.FeaturesDict) -> dict[str, LeafFeature]:
  """The leaves of an RLDS episode FeaturesDict, keyed by path (``"steps/action/..."``)."""
  leaves: dict[str, LeafFeature] = {}

  def visit(feature: Any, path: str, per_step: bool) -> None:
    if isinstance(feature, tfds.features.Dataset):
      visit(feature.feature, path, True)
    elif isinstance(feature, tfds.features.FeaturesDict):
      for key, child in feature.items():
        visit(child, f"{path}/{key}" if path else key, per_step)
    else:
      if isinstance(feature, tfds.features.Image):
        kind = "image"
      elif isinstance(feature, tfds.features.Text):
        kind = "text"
      else:
        kind = "tensor"
      leaves[path] = LeafFeature(path, feature.shape, feature.np_dtype, kind, per_step)

  visit(features, "", False)
  return leaves


class _TFRecordShard:
  """Random access to the records of one TFRecord file (opened and indexed on first use).

  Header CRCs are checked when the file is indexed, a record's data CRC when it is read.
  """

  def __init__(self, path: str, num_records: int):
    self.path = path
    self._num_records = num_records
    self._offsets: list[tuple[int, int]] | None = None
    self._lock = threading.Lock()
    self._file: storage.RandomAccessFile | None = None

  def _opened(self) -> tuple[list[tuple[int, int]], storage.RandomAccessFile]:
    """(record offsets, open file), opening and indexing the file on first use."""
    with self._lock:
      if self._file is None:
        file = storage.RandomAccessFile(self.path)
        try:
          offsets = tfrecord.index_records(file.pread, file.size, self.path)
          if len(offsets) != self._num_records:
            raise IOError(f"{self.path}: expected {self._num_records} TFRecord records "
                          f"(dataset_info.json), found {len(offsets)}")
        except BaseException:
          file.close()
          raise
        self._offsets, self._file = offsets, file
      return self._offsets, self._file

  def read(self, index: int) -> bytes:
    offsets, file = self._opened()
    offset, length = offsets[index]
    return tfrecord.check_data(file.pread(length + tfrecord.FOOTER_BYTES, offset),
                               length, self.path, index, offset - tfrecord.HEADER_BYTES)

  def close(self) -> None:
    """Closes the file (a later read opens and indexes it again)."""
    with self._lock:
      if self._file is not None:
        self._file.close()
      self._offsets, self._file = None, None


class _ArrayRecordShard:
  """Random access to the records of one ArrayRecord file (opened on first use)."""

  def __init__(self, path: str, num_records: int):
    self.path = path
    self._num_records = num_records
    self._reader = None
    self._lock = threading.Lock()

  def read(self, index: int) -> bytes:
    with self._lock:
      if self._reader is None:
        reader = array_record_module.ArrayRecordReader(self.path, "readahead_buffer_size:0")
        found = reader.num_records()
        if found != self._num_records:
          reader.close()
          raise IOError(f"{self.path}: expected {self._num_records} records, found {found}")
        self._reader = reader
      return self._reader.read([index])[0]

  def close(self) -> None:
    """Closes the reader (a later read opens it again)."""
    with self._lock:
      if self._reader is not None:
        self._reader.close()
      self._reader = None


@dataclasses.dataclass(frozen=True)
class EpisodeRef:
  """Where an episode lives: for error messages and reading."""

  shard: int
  index_in_shard: int
  split: str  # the dataset split holding it, e.g. "train" (also for sliced split strings)
  index: int  # its index in that whole split (stable under slicing and host sharding)


class EpisodeSource:
  """The episodes of one split of a local or remote RLDS dataset, readable by index.

  Args:
    dataset: a dataset folder or "name:version" (see :func:`resolve_dataset_dir`).
    split: a TFDS split string, e.g. "train", "train[:95%]".
    data_dir: the TFDS data dir for "name:version".
    process_index, process_count: this host's share: episodes ``i`` of the split with
      ``i % process_count == process_index``.
  """

  def __init__(self, dataset: str, split: str = "train", data_dir: str | None = None,
               process_index: int = 0, process_count: int = 1):
    self.dataset_dir = resolve_dataset_dir(dataset, data_dir)
    check_feature_classes(self.dataset_dir)
    builder = tfds.builder_from_directory(self.dataset_dir)
    check_version(self.dataset_dir, str(builder.info.version))
    self.name = builder.info.name
    self.features: tfds.features.FeaturesDict = builder.info.features
    self.leaves = leaf_features(self.features)
    if not any(leaf.per_step for leaf in self.leaves.values()):
      raise ValueError(f"dataset {self.name!r} ({self.dataset_dir}): not an RLDS dataset "
                       "(no 'steps' feature)")
    file_format = builder.info.file_format or tfds.core.FileFormat.TFRECORD
    shard_class = {tfds.core.FileFormat.TFRECORD: _TFRecordShard,
                   tfds.core.FileFormat.ARRAY_RECORD: _ArrayRecordShard}.get(file_format)
    if shard_class is None:
      raise ValueError(f"dataset {self.name!r}: file format {file_format.value!r} is not "
                       "supported (tfrecord or array_record)")
    if shard_class is _ArrayRecordShard and storage.is_remote(self.dataset_dir):
      raise ValueError(f"dataset {self.dataset_dir}: ArrayRecord shards are read with "
                       "ArrayRecordReader, which opens local files only; copy the folder to "
                       "local disk, or store the dataset as TFRecord")
    try:
      instructions = builder.info.splits[split].file_instructions
    except (KeyError, ValueError) as e:
      raise ValueError(f"dataset {self.name!r}: bad split {split!r} (splits: "
                       f"{list(builder.info.splits)}): {e}") from None
    shard_start = {}  # file -> (split, index of its first episode in the split)
    for name, info in builder.info.splits.items():
      start = 0
      for whole_file in info.file_instructions:
        shard_start[os.fspath(whole_file.filename)] = (name, start)
        start += whole_file.examples_in_shard
    self._shards = []
    refs = []
    for instruction in instructions:
      filename = os.fspath(instruction.filename)
      split_name, start = shard_start[filename]
      shard_id = len(self._shards)
      self._shards.append(shard_class(filename, instruction.examples_in_shard))
      for j in range(instruction.skip, instruction.skip + instruction.take):
        refs.append(EpisodeRef(shard_id, j, split_name, start + j))
    if not 0 <= process_index < process_count:
      raise ValueError(f"process_index {process_index} not in [0, {process_count})")
    self.episodes: list[EpisodeRef] = [
        ref for i, ref in enumerate(refs) if i % process_count == process_index]
    if not self.episodes:
      raise ValueError(f"dataset {self.name!r} split {split!r}: no episodes for process "
                       f"{process_index} of {process_count} ({len(refs)} in the split)")
    self.split = split

  def __len__(self) -> int:
    return len(self.episodes)

  def describe(self, i: int) -> str:
    """Human-readable location of episode ``i``, for error messages."""
    ref = self.episodes[i]
    return (f"dataset {self.name!r} episode {ref.index} of split {ref.split!r} "
            f"(record {ref.index_in_shard} of {os.path.basename(self._shards[ref.shard].path)})")

  def read(self, i: int, keys: Sequence[str] | None = None) -> dict[str, Any]:
    """Parses episode ``i`` into a flat dict {path: value} (``keys``: only those paths)."""
    ref = self.episodes[i]
    record = self._shards[ref.shard].read(ref.index_in_shard)
    return parse_episode(record, self.leaves, keys, where=self.describe(i))

  def close(self) -> None:
    """Closes the shard files opened so far (one per shard read: without it a process that
    opens many sources, e.g. the validation pass and then training, keeps every one's files
    open). Call it when no read is running; a later read opens its shard again."""
    for shard in self._shards:
      shard.close()

  def __enter__(self) -> "EpisodeSource":
    return self

  def __exit__(self, *exc_info) -> None:
    self.close()


def _feature_values(feature: tf_example_pb2.Feature) -> Any:
  kind = feature.WhichOneof("kind")
  return getattr(feature, kind).value if kind else []


def parse_episode(record: bytes, leaves: Mapping[str, LeafFeature],
                  keys: Sequence[str] | None = None, where: str = "episode") -> dict[str, Any]:
  """Parses one serialized RLDS episode (a ``tf.train.Example``) into numpy.

  Step tensors become arrays [T, *shape] of the feature dtype; image and text leaves become
  lists of T bytes (per-step) or one bytes value; episode-level tensors are arrays of their
  shape. Raises ValueError naming ``where`` and the key on malformed records.
  """
  example = tf_example_pb2.Example.FromString(record)
  feature_map = example.features.feature
  wanted = list(leaves) if keys is None else list(keys)
  step_paths = [p for p in leaves if leaves[p].per_step]
  num_steps = None
  for path in step_paths:  # T from the first step flag / scalar present
    if leaves[path].kind == "tensor" and leaves[path].shape == () and path in feature_map:
      num_steps = len(_feature_values(feature_map[path]))
      break
  out: dict[str, Any] = {}
  for path in wanted:
    if path not in leaves:
      raise KeyError(f"{where}: no feature {path!r}; features: {sorted(leaves)}")
    leaf = leaves[path]
    values = _feature_values(feature_map[path]) if path in feature_map else []
    if leaf.kind in ("image", "text"):
      value = list(values)
      if not leaf.per_step:
        if len(value) != 1:
          raise ValueError(f"{where}, key {path!r}: expected 1 value, found {len(value)}")
        value = value[0]
      elif num_steps is not None and len(value) != num_steps:
        raise ValueError(f"{where}, key {path!r}: expected {num_steps} steps, found "
                         f"{len(value)}")
      out[path] = value
      continue
    if values and isinstance(values[0], bytes):
      raise ValueError(f"{where}, key {path!r}: tensor stored as bytes (an encoded Tensor "
                       "feature), which this reader does not support")
    array = np.asarray(values, dtype=leaf.dtype if leaf.dtype != np.bool_ else np.int64)
    size = int(np.prod(leaf.shape))
    if leaf.per_step:
      steps = num_steps if num_steps is not None else (array.size // size if size else 0)
      expected = (steps, *leaf.shape)
    else:
      expected = leaf.shape
    if array.size != int(np.prod(expected)):
      raise ValueError(f"{where}, key {path!r}: expected shape {expected}, found "
                       f"{array.size} values")
    out[path] = array.reshape(expected).astype(leaf.dtype, copy=False)
  return out
