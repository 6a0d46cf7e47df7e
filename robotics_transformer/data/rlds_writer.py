"""Resumable writer of RLDS datasets in the ``fractal20220817_data`` feature schema.

The output is an ordinary TFDS dataset folder, ``<data_dir>/<name>/<version>/``, readable with
``tfds.builder_from_directory`` (and by ``robotics_transformer.data`` or any RLDS tool). The
feature schema is :func:`fractal_features` (see
:mod:`robotics_transformer.data.fractal_schema`); only the image shape may differ from fractal.

Stable API (the simulator's collect CLI builds on it)::

    with FractalRLDSWriter(data_dir, "sim_demos", version="1.0.0", image_shape=(128, 160, 3),
                           episodes_per_shard=32) as writer:
      for key, episode in my_episodes():          # keys must be unique strings
        if key in writer.completed_keys:           # written by an earlier (crashed) run
          continue
        writer.add_episode(episode["steps"], episode_metadata=episode.get("metadata"), key=key)
    # leaving the `with` block (or writer.close()) writes the last, partial shard

``steps`` is a dict of numpy arrays with a leading time axis T >= 1::

    {"observation": {"image": uint8[T, H, W, 3], "natural_language_embedding": f32[T, 512],
                     "natural_language_instruction": str or str/bytes[T],
                     <every key of ROBOT_STATE_SHAPES>: f32[T, *shape]},
     "action": {<every key of the RT-1 action spec>: [T, dim]},  # terminate_episode int one-hot
     "reward": f32[T], "is_terminal": bool[T],
     "is_first": bool[T], "is_last": bool[T]}  # optional; RLDS convention when absent

:func:`zero_robot_state` gives explicit zeros for the robot-state keys a data source lacks.
``episode_metadata`` is ``{"aspects": {...}, "attributes": {...}}`` with any subset of the
fractal fields; fields left out are written as False / 0 / "" (see
:func:`default_episode_metadata`); unknown fields raise.

Resumability (crash safety): episodes are buffered in memory and written a shard at a time
(``episodes_per_shard`` episodes). A shard is written to a temporary file, renamed into place,
and only then recorded in ``rlds_writer_state.json`` (itself replaced atomically), which lists
every finished shard with the keys of its episodes. ``dataset_info.json`` and
``features.json`` are rebuilt from that state after every shard, so the folder is a valid,
readable TFDS dataset of all finished shards at any time. Opening a writer on an existing folder
resumes it: the configuration must match the recorded one (clear error otherwise), leftover
temporary files and shard files not recorded in the state are deleted, and
``completed_keys`` / ``num_episodes`` report what is already written, so a re-run skips it.
Episodes of a shard that was not finished when the process died are lost and must be
re-generated (they are not in ``completed_keys``). One writer per folder at a time: a writer
holds ``rlds_writer.lock`` there from its opening to its close, and a second one (another
process resuming the same collection) waits for it, then resumes what the first wrote.

No TensorFlow: images are encoded with Pillow (:func:`image_ops.encode_image`), examples
serialised by TFDS's ``ExampleSerializer`` (its own copy of the ``tf.train.Example`` proto) and
TFRecord files framed by :mod:`robotics_transformer.data.tfrecord`. The files are the bytes that
TFDS's encoding (JPEG and PNG images) and ``tf.io.TFRecordWriter`` write, with each example
serialised deterministically, so the same on every run.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import tensorflow_datasets as tfds
from tensorflow_datasets.core import example_serializer
from tensorflow_datasets.core import naming
from tensorflow_datasets.core.utils.lazy_imports_utils import array_record_module

from robotics_transformer.data import fractal_schema
from robotics_transformer.data import image_ops
from robotics_transformer.data import storage
from robotics_transformer.data import tfrecord
from robotics_transformer.data.fractal_schema import fractal_features

__all__ = [
    "FractalRLDSWriter", "fractal_features", "default_episode_metadata", "zero_robot_state",
    "validate_episode_steps", "validate_episode_metadata", "STATE_FILENAME", "EpisodeSerializer",
    "write_shard", "shard_template", "write_dataset_info",
]

STATE_FILENAME = "rlds_writer_state.json"
# Held by a writer from its opening to its close (``storage.exclusive``).
LOCK_FILENAME = "rlds_writer.lock"
_INFO_STAGING = ".dataset_info.staging"
_STATE_FORMAT = 1
_FILE_FORMATS = ("tfrecord", "array_record")
# The template of TFDS's SequentialWriter: shard files need no total count.
_SHARD_TEMPLATE = "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_INDEX}"


def default_episode_metadata() -> dict[str, dict[str, Any]]:
  """Episode metadata with every fractal field set to False / 0 / ""."""
  attributes: dict[str, Any] = {}
  for key in fractal_schema.ATTRIBUTE_KEYS:
    attributes[key] = 0
    attributes[f"{key}_name"] = ""
  return {"aspects": {k: False for k in fractal_schema.ASPECT_KEYS}, "attributes": attributes}


def zero_robot_state(num_steps: int) -> dict[str, np.ndarray]:
  """Zero float32 arrays [num_steps, *shape] for every fractal robot-state observation key."""
  return {k: np.zeros((num_steps, *s), np.float32)
          for k, s in fractal_schema.ROBOT_STATE_SHAPES.items()}


def _check_keys(got: Mapping[str, Any], expected: Iterable[str], where: str,
                optional: Iterable[str] = ()) -> None:
  if not isinstance(got, Mapping):
    raise TypeError(f"{where}: expected a dict, got {type(got).__name__}")
  expected = set(expected)
  missing = sorted(expected - set(got))
  unknown = sorted(set(got) - expected - set(optional))
  if missing or unknown:
    raise KeyError(f"{where}: missing keys {missing}, unknown keys {unknown} "
                   f"(expected {sorted(expected)})")


def _check_array(value: Any, where: str, shape: tuple[int, ...], kind: str,
                 dtype: np.dtype) -> np.ndarray:
  """Checks shape and dtype kind ('f' float, 'i' integer, 'b' bool, 'u' uint8); returns cast."""
  array = np.asarray(value)
  if array.shape != shape:
    raise ValueError(f"{where}: expected shape {shape}, got {array.shape}")
  ok = {"f": "fiu", "i": "iu", "b": "b", "u": "u"}[kind]
  if array.dtype.kind not in ok or (kind == "u" and array.dtype != np.uint8):
    raise ValueError(f"{where}: expected dtype {np.dtype(dtype)}, got {array.dtype}")
  if kind == "f" and not np.all(np.isfinite(array)):
    raise ValueError(f"{where}: contains NaN or Inf")
  return array.astype(dtype, copy=False)


def validate_episode_steps(steps: Mapping[str, Any],
                           image_shape: tuple[int, int, int]) -> dict[str, Any]:
  """Checks one episode's ``steps`` dict against the fractal schema.

  Returns the steps with dtypes cast to the schema's, the instruction as a [T] array of
  bytes, and ``is_first`` / ``is_last`` filled in by the RLDS convention when absent.
  Raises KeyError / ValueError / TypeError naming the key, expected and found.
  """
  _check_keys(steps, ("observation", "action", "reward", "is_terminal"), "steps",
              optional=("is_first", "is_last"))
  reward = np.asarray(steps["reward"])
  if reward.ndim != 1:
    raise ValueError(f"steps/reward: expected shape (T,), got {reward.shape}")
  num_steps = reward.shape[0]
  if num_steps == 0:
    raise ValueError("steps: the episode is empty (T = 0)")
  out: dict[str, Any] = {
      "reward": _check_array(reward, "steps/reward", (num_steps,), "f", np.float32)}

  convention = {"is_first": np.arange(num_steps) == 0,
                "is_last": np.arange(num_steps) == num_steps - 1}
  for key in fractal_schema.STEP_FLAG_KEYS:
    if key not in steps:
      out[key] = convention[key]
      continue
    flag = _check_array(steps[key], f"steps/{key}", (num_steps,), "b", np.bool_)
    if key in convention and not np.array_equal(flag, convention[key]):
      raise ValueError(f"steps/{key}: expected True exactly at step "
                       f"{0 if key == 'is_first' else num_steps - 1}, got {flag.tolist()}")
    out[key] = flag
  if np.any(out["is_terminal"][:-1]):
    raise ValueError("steps/is_terminal: may only be True at the last step, got "
                     f"{out['is_terminal'].tolist()}")

  obs_in = steps["observation"]
  _check_keys(obs_in, ("image", "natural_language_embedding", "natural_language_instruction",
                       *fractal_schema.ROBOT_STATE_SHAPES), "steps/observation")
  obs = {
      "image": _check_array(obs_in["image"], "steps/observation/image",
                            (num_steps, *image_shape), "u", np.uint8),
      "natural_language_embedding": _check_array(
          obs_in["natural_language_embedding"], "steps/observation/natural_language_embedding",
          (num_steps, fractal_schema.EMBEDDING_SIZE), "f", np.float32),
  }
  instruction = obs_in["natural_language_instruction"]
  if isinstance(instruction, (str, bytes)):
    instruction = [instruction] * num_steps
  instruction = np.asarray(instruction, dtype=object)
  if instruction.shape != (num_steps,) or not all(
      isinstance(s, (str, bytes)) for s in instruction):
    raise ValueError("steps/observation/natural_language_instruction: expected a str or "
                     f"{num_steps} strings, got {instruction!r:.200}")
  obs["natural_language_instruction"] = np.array(
      [s.encode() if isinstance(s, str) else s for s in instruction], dtype=object)
  for key, shape in fractal_schema.ROBOT_STATE_SHAPES.items():
    obs[key] = _check_array(obs_in[key], f"steps/observation/{key}", (num_steps, *shape),
                            "f", np.float32)
  out["observation"] = obs

  act_in = steps["action"]
  _check_keys(act_in, fractal_schema.ACTION_SHAPES, "steps/action")
  action = {}
  for key, shape in fractal_schema.ACTION_SHAPES.items():
    dtype = fractal_schema.ACTION_DTYPES[key]
    kind = "i" if dtype.kind in "iu" else "f"
    action[key] = _check_array(act_in[key], f"steps/action/{key}", (num_steps, *shape), kind,
                               dtype)
  one_hot = action["terminate_episode"]
  if np.any((one_hot != 0) & (one_hot != 1)) or np.any(one_hot.sum(-1) != 1):
    raise ValueError("steps/action/terminate_episode: expected a one-hot per step, got "
                     f"{one_hot.tolist()!s:.200}")
  out["action"] = action
  return out


def validate_episode_metadata(metadata: Mapping[str, Any] | None
                              ) -> dict[str, dict[str, Any]]:
  """Checks one episode's ``episode_metadata`` (any subset of the fractal schema's fields).

  Returns every field of :func:`default_episode_metadata`, the given values in place of the
  defaults. Raises KeyError naming an unknown group or field, and TypeError naming a group
  that is not a dict or a field whose value is not a str (``*_name``), a bool (``aspects``)
  or an int (the other ``attributes``).
  """
  full = default_episode_metadata()
  if metadata is None:
    return full
  _check_keys(metadata, (), "episode_metadata", optional=full)
  for group, fields in metadata.items():
    _check_keys(fields, (), f"episode_metadata/{group}", optional=full[group])
    for key, value in fields.items():
      where = f"episode_metadata/{group}/{key}"
      if key.endswith("_name"):
        if not isinstance(value, (str, bytes)):
          raise TypeError(f"{where}: expected a str, got {type(value).__name__}")
      elif group == "aspects":
        if not isinstance(value, (bool, np.bool_)):
          raise TypeError(f"{where}: expected a bool, got {type(value).__name__}")
      elif isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{where}: expected an int, got {type(value).__name__}")
      full[group][key] = value
  return full


class EpisodeSerializer:
  """Episode dicts (numpy, images as uint8 arrays) -> serialised ``tf.train.Example`` bytes.

  Images are encoded here with :func:`image_ops.encode_image` and handed to TFDS as bytes, so
  TFDS never needs TensorFlow's image encoders; the rest is TFDS's ``encode_example`` and
  ``ExampleSerializer``. The proto is serialised deterministically (feature map sorted by key):
  TFDS's own ``serialize_example`` writes the map in the protobuf runtime's hash order, which
  changes from process to process, so the same episode would give different bytes on every run.
  Does not validate (see :func:`validate_episode_steps`).
  """

  def __init__(self, features: tfds.features.FeaturesDict, image_encoding: str):
    self.features = features
    self.image_encoding = image_encoding
    self._serializer = example_serializer.ExampleSerializer(features.get_serialized_info())

  def __call__(self, example: Mapping[str, Any]) -> bytes:
    """Serialises ``{"steps": {..., "observation": {"image": uint8 [T, H, W, 3]}}, ...}``."""
    steps = example["steps"]
    observation = dict(steps["observation"])
    observation["image"] = [image_ops.encode_image(frame, self.image_encoding)
                            for frame in np.asarray(observation["image"])]
    example = {**example, "steps": {**steps, "observation": observation}}
    proto = self._serializer.get_tf_example(self.features.encode_example(example))
    return proto.SerializeToString(deterministic=True)


def shard_template(dataset_dir: str, name: str, split: str,
                   file_format: str) -> naming.ShardedFileTemplate:
  """Shard file names ``<name>-<split>.<tfrecord|array_record>-<5-digit index>``."""
  return naming.ShardedFileTemplate(
      data_dir=dataset_dir, template=_SHARD_TEMPLATE, dataset_name=name, split=split,
      filetype_suffix=tfds.core.FileFormat.from_value(file_format).file_suffix)


def write_shard(path: str, records: Sequence[bytes], file_format: str) -> None:
  """Writes ``records`` to ``path`` as one TFRecord or ArrayRecord file, atomically (via .tmp)."""
  tmp_path = f"{path}.tmp"
  if file_format == "tfrecord":
    tfrecord.write_tfrecord(tmp_path, records)
  elif file_format == "array_record":
    file_writer = array_record_module.ArrayRecordWriter(tmp_path, "group_size:1")
    for record in records:
      file_writer.write(record)
    file_writer.close()
  else:
    raise ValueError(f"file_format: expected one of {_FILE_FORMATS}, got {file_format!r}")
  os.replace(tmp_path, path)


def dataset_folder(data_dir: str | os.PathLike, name: str, version: str) -> str:
  """The folder ``FractalRLDSWriter(data_dir, name, version)`` writes (and
  ``tfds.builder_from_directory`` reads): ``<data_dir>/<name>/<version>``."""
  return os.path.join(os.fspath(data_dir), name, str(tfds.core.Version(version)))


def write_dataset_info(dataset_dir: str, name: str, version: str,
                       features: tfds.features.FeaturesDict, file_format: str, split: str,
                       shard_lengths: Sequence[int], num_bytes: int,
                       description: str = "") -> None:
  """Writes ``dataset_info.json`` and ``features.json`` of one split into ``dataset_dir``."""
  info = tfds.core.DatasetInfo(
      builder=tfds.core.DatasetIdentity(
          name=name, version=tfds.core.Version(version), data_dir=dataset_dir,
          module_name=__name__),
      description=description or
      f"RLDS episodes in the {fractal_schema.FRACTAL_NAME} feature schema.",
      features=features)
  info.set_file_format(file_format)
  info.set_splits(tfds.core.SplitDict([tfds.core.SplitInfo(
      name=split, shard_lengths=list(shard_lengths), num_bytes=int(num_bytes),
      filename_template=shard_template(dataset_dir, name, split, file_format))]))
  # Written aside, then renamed into place file by file: a reader opening the folder meanwhile
  # (a training process on a collection being resumed) never sees a half-written JSON.
  staging = os.path.join(dataset_dir, _INFO_STAGING)
  shutil.rmtree(staging, ignore_errors=True)
  os.makedirs(staging)
  info.write_to_directory(staging)
  for filename in os.listdir(staging):
    os.replace(os.path.join(staging, filename), os.path.join(dataset_dir, filename))
  os.rmdir(staging)


class FractalRLDSWriter:
  """Writes episodes in the fractal RLDS schema, one shard of episodes at a time, resumably.

  Args:
    data_dir: the TFDS data dir; the dataset goes to ``<data_dir>/<name>/<version>/``.
    name: dataset name (a TFDS name: lower case letters, digits and underscores).
    version: "MAJOR.MINOR.PATCH".
    image_shape: (height, width, 3) of the images; fractal is (256, 320, 3).
    episodes_per_shard: episodes buffered and written per shard file.
    file_format: "tfrecord" (as fractal) or "array_record" (random access, e.g. with grain).
    split: the split written.
    image_encoding: "jpeg" (as fractal) or "png" (lossless).
    description: dataset description stored in ``dataset_info.json``.
  """

  def __init__(self, data_dir: str | os.PathLike, name: str, version: str = "1.0.0",
               image_shape: tuple[int, int, int] = fractal_schema.FRACTAL_IMAGE_SHAPE,
               episodes_per_shard: int = 64, file_format: str = "tfrecord",
               split: str = "train", image_encoding: str = "jpeg", description: str = ""):
    storage.refuse_remote_write(data_dir, "data_dir")
    if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
      raise ValueError(f"name: expected lower-case letters, digits and '_', got {name!r}")
    if not re.fullmatch(r"[a-z][a-z0-9_]*", split):
      raise ValueError(f"split: expected lower-case letters, digits and '_', got {split!r}")
    if file_format not in _FILE_FORMATS:
      raise ValueError(f"file_format: expected one of {_FILE_FORMATS}, got {file_format!r}")
    if int(episodes_per_shard) < 1:
      raise ValueError(f"episodes_per_shard: expected >= 1, got {episodes_per_shard}")
    self._version = str(tfds.core.Version(version))
    self._image_shape = fractal_schema.check_image_shape(image_shape)
    self._name = name
    self._split = split
    self._file_format = file_format
    self._image_encoding = image_encoding
    self._description = description
    self._episodes_per_shard = int(episodes_per_shard)
    self._dir = dataset_folder(data_dir, name, self._version)
    self._features = fractal_features(self._image_shape, image_encoding)
    self._serialize = EpisodeSerializer(self._features, image_encoding)
    self._template = shard_template(self._dir, name, split, file_format)
    self._pending: list[tuple[str, bytes]] = []
    self._closed = False
    os.makedirs(self._dir, exist_ok=True)
    self._lock = contextlib.ExitStack()
    self._lock.enter_context(storage.exclusive(os.path.join(self._dir, LOCK_FILENAME),
                                               f"FractalRLDSWriter({self._dir})"))
    try:
      self._shards: list[dict[str, Any]] = self._load_state()
      self._keys: set[str] = {k for shard in self._shards for k in shard["keys"]}
      self._remove_unrecorded_files()
      self._save_state()
      self._write_dataset_info()
    except BaseException:
      self._lock.close()
      raise

  # --- public API -------------------------------------------------------------------------

  @property
  def dataset_dir(self) -> str:
    """``<data_dir>/<name>/<version>``: pass it to ``tfds.builder_from_directory``."""
    return self._dir

  @property
  def completed_keys(self) -> frozenset[str]:
    """Keys of the episodes in finished shards (on disk; survive a crash)."""
    return frozenset(self._keys)

  @property
  def num_episodes(self) -> int:
    """Episodes in finished shards plus those buffered for the next shard."""
    return sum(len(s["keys"]) for s in self._shards) + len(self._pending)

  def add_episode(self, steps: Mapping[str, Any],
                  episode_metadata: Mapping[str, Any] | None = None,
                  key: str | None = None) -> None:
    """Validates and buffers one episode; writes a shard when ``episodes_per_shard`` are buffered.

    Args:
      steps: the episode's steps, numpy arrays with a leading T (see the module docstring).
      episode_metadata: ``{"aspects": {...}, "attributes": {...}}``, any subset of fields.
      key: a unique id of the episode (e.g. "pick_coke/seed_17"); defaults to its index.
    """
    if self._closed:
      raise RuntimeError(f"FractalRLDSWriter({self._dir}) is closed")
    key = str(self.num_episodes) if key is None else str(key)
    if key in self._keys or any(key == k for k, _ in self._pending):
      raise ValueError(f"key: episode {key!r} was already written to {self._dir}")
    try:
      example = {"steps": validate_episode_steps(steps, self._image_shape),
                 **validate_episode_metadata(episode_metadata)}
    except (KeyError, ValueError, TypeError) as e:
      raise type(e)(f"episode {key!r}: {e.args[0]}") from None
    self._pending.append((key, self._serialize(example)))
    if len(self._pending) >= self._episodes_per_shard:
      self.flush()

  def flush(self) -> None:
    """Writes the buffered episodes (if any) as one shard, atomically."""
    if not self._pending:
      return
    index = len(self._shards)
    path = os.fspath(self._template.sharded_filepath(shard_index=index, num_shards=None))
    records = [record for _, record in self._pending]
    write_shard(path, records, self._file_format)
    self._shards.append({"file": os.path.basename(path),
                         "keys": [key for key, _ in self._pending],
                         "num_bytes": sum(len(r) for r in records)})
    self._keys.update(key for key, _ in self._pending)
    self._pending = []
    self._save_state()
    self._write_dataset_info()

  def close(self) -> None:
    """Writes the last (partial) shard and the final dataset_info, then lets another writer
    open the folder. Idempotent."""
    if not self._closed:
      try:
        self.flush()
      finally:
        self._closed = True
        self._lock.close()

  def __enter__(self) -> "FractalRLDSWriter":
    return self

  def __exit__(self, *exc_info) -> None:
    self.close()

  # --- state ------------------------------------------------------------------------------

  def _config(self) -> dict[str, Any]:
    return {"format": _STATE_FORMAT, "name": self._name, "version": self._version,
            "split": self._split, "image_shape": list(self._image_shape),
            "image_encoding": self._image_encoding, "file_format": self._file_format}

  def _load_state(self) -> list[dict[str, Any]]:
    path = os.path.join(self._dir, STATE_FILENAME)
    if not os.path.exists(path):
      if any(f.endswith(".json") for f in os.listdir(self._dir)):
        raise FileExistsError(
            f"{self._dir} holds a dataset not written by FractalRLDSWriter (no {STATE_FILENAME})")
      return []
    with open(path) as f:
      state = json.load(f)
    recorded = {k: state.get(k) for k in self._config()}
    if recorded != self._config():
      diff = {k: (recorded[k], v) for k, v in self._config().items() if recorded[k] != v}
      raise ValueError(f"{self._dir}: cannot resume, the existing dataset was written with a "
                       f"different configuration (key: (recorded, requested)) {diff}")
    for shard in state["shards"]:
      if not os.path.exists(os.path.join(self._dir, shard["file"])):
        raise FileNotFoundError(
            f"{self._dir}: shard {shard['file']} is recorded in {STATE_FILENAME} but missing")
    return state["shards"]

  def _save_state(self) -> None:
    path = os.path.join(self._dir, STATE_FILENAME)
    with open(f"{path}.tmp", "w") as f:
      json.dump({**self._config(), "shards": self._shards}, f, indent=1)
    os.replace(f"{path}.tmp", path)

  def _remove_unrecorded_files(self) -> None:
    """Deletes temporary files and shards of a crashed run that the state does not list."""
    recorded = {s["file"] for s in self._shards}
    prefix = f"{self._name}-{self._split}."
    for filename in os.listdir(self._dir):
      if filename.endswith(".tmp") or (filename.startswith(prefix) and filename not in recorded):
        os.remove(os.path.join(self._dir, filename))

  def _write_dataset_info(self) -> None:
    write_dataset_info(self._dir, self._name, self._version, self._features, self._file_format,
                       self._split, [len(s["keys"]) for s in self._shards],
                       sum(s["num_bytes"] for s in self._shards), self._description)
