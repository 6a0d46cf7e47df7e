"""The RT-1 training input pipeline: RLDS datasets -> sharded, prefetched global ``jax.Array``s.

Stages (per host): :class:`~robotics_transformer.data.sources.EpisodeSource` (local TFDS
folder, split by episode, this host's share) -> adapter (RT-1 keys, validation) -> hold-out
filter -> decode + resize once per frame -> windows of ``time_sequence_length`` ending at every
step, shuffled within segments (:mod:`~robotics_transformer.data.episode_stream`) -> weighted
mixture, per-window augmentation, numpy batches (:mod:`~robotics_transformer.data.batching`)
-> a background thread placing each batch on the devices of a ``jax.sharding.Mesh`` as global
arrays sharded along ``batch_axis`` (``jax.make_array_from_process_local_data``) -> a queue of
``prefetch_batches``.

Batches follow the "Training batches" format of docs/conventions.md::

    {"observation": {"image": uint8[B, T, H, W, 3], "natural_language_embedding": f32[B, T, 512]},
     "action": {key: [B, T, dim]}, "pad_mask": bool[B, T], "loss_mask": f32[B]}

Multi-host: each host reads episodes ``i % process_count == process_index`` of every split and
builds ``batch_size / process_count`` windows per step; together they form the global batch.

Resuming: ``iterator.state()`` is a small JSON-serialisable dict describing the position after
the last batch returned by ``next``. Save it with the checkpoint and pass it back as
``make_train_iterator(config, state=...)``: the restarted iterator yields exactly the batches
the uninterrupted one would have (same order, same augmentation; independent of num_workers
and prefetch_batches). The state records a fingerprint of the order-relevant config (datasets
by ``<name>/<version>``, splits, weights, seed, batch size, window, image size, segmenting,
hold-out, augmentation, process layout); restoring into a different one raises.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import os
import queue
import threading
from typing import Any

import jax
import ml_collections
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from robotics_transformer.data import adapters as adapters_lib
from robotics_transformer.data.batching import Augmentation, WindowBatcher
from robotics_transformer.data.episode_stream import EpisodeStream
from robotics_transformer.data.holdout import InstructionHoldOut
from robotics_transformer.data.sources import EpisodeSource

MODES = ("train", "eval")
_STATE_VERSION = 1


def _dataset_adapter(dataset_cfg: ml_collections.ConfigDict) -> adapters_lib.DatasetAdapter:
  adapter = adapters_lib.get_adapter(dataset_cfg.adapter)
  changes: dict[str, Any] = {}
  if dataset_cfg.key_map:
    changes["key_map"] = dict(dataset_cfg.key_map)
  if dataset_cfg.relabel_instruction is not None:
    changes["relabel_instruction"] = dataset_cfg.relabel_instruction
  return adapter.replace(**changes) if changes else adapter


def _fingerprint(config: ml_collections.ConfigDict, mode: str, process_index: int,
                 process_count: int) -> str:
  datasets = {}
  for label, dataset_cfg in sorted(config.datasets.items()):
    entry = dataset_cfg.to_dict()
    entry.pop("data_dir")  # where the files are mounted may change between runs
    if os.sep in entry["dataset"]:  # a folder: keep <name>/<version> only
      entry["dataset"] = "/".join(os.path.normpath(entry["dataset"]).split(os.sep)[-2:])
    datasets[label] = entry
  relevant = {
      "mode": mode, "process": [process_index, process_count], "datasets": datasets,
      **{k: config[k] for k in ("batch_size", "time_sequence_length", "image_height",
                                "image_width", "seed", "shuffle", "segment_episodes",
                                "episode_start_padding", "crop_augmentation",
                                "mask_last_step")},
      "held_out": sorted(config.held_out_instructions),
      "photometric": config.photometric.to_dict(),
  }
  return hashlib.sha256(json.dumps(relevant, sort_keys=True, default=str).encode()).hexdigest()[:16]


def build_batcher(config: ml_collections.ConfigDict, mode: str = "train", *,
                  process_index: int = 0, process_count: int = 1,
                  pool: concurrent.futures.ThreadPoolExecutor) -> WindowBatcher:
  """The numpy stage of the pipeline for this host (no devices involved)."""
  if mode not in MODES:
    raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
  if not config.datasets:
    raise ValueError("config.datasets is empty")
  if config.batch_size % process_count:
    raise ValueError(f"batch_size {config.batch_size} is not divisible by the "
                     f"{process_count} processes")
  training = mode == "train"
  holdout = InstructionHoldOut(config.held_out_instructions if training else ())
  streams, weights = [], []
  for stream_id, (label, dataset_cfg) in enumerate(sorted(config.datasets.items())):
    source = EpisodeSource(
        dataset_cfg.dataset, dataset_cfg.train_split if training else dataset_cfg.eval_split,
        data_dir=dataset_cfg.data_dir or config.data_dir, process_index=process_index,
        process_count=process_count)
    streams.append(EpisodeStream(
        source, _dataset_adapter(dataset_cfg),
        image_size=(config.image_height, config.image_width), holdout=holdout,
        seed=config.seed, stream_id=stream_id, shuffle=training and config.shuffle,
        repeat=training, segment_episodes=config.segment_episodes, pool=pool,
        invalid_episodes=config.invalid_episodes))
    weights.append(dataset_cfg.weight)
  augmentation = Augmentation(
      crop=training and config.crop_augmentation,
      photometric=training and config.photometric.enabled,
      brightness=config.photometric.brightness, contrast=config.photometric.contrast,
      saturation=config.photometric.saturation)
  return WindowBatcher(
      streams, weights, batch_size=config.batch_size // process_count,
      window=config.time_sequence_length, padding=config.episode_start_padding,
      augmentation=augmentation, seed=config.seed, process_index=process_index, pool=pool,
      sequential=not training, num_batches=None if training else config.eval_num_batches,
      mask_last_step=config.mask_last_step)


class DeviceIterator:
  """Iterator of global ``jax.Array`` batches, prefetched by a background thread.

  ``next(it)`` returns the batch dict; :meth:`state` the position after it; :meth:`close`
  stops the threads (also on ``with`` exit). ``with_info=True`` makes ``next`` return
  ``(batch, info)`` where ``info`` (host numpy) names each window's dataset, episode, end step,
  instruction and whether it is padding.
  """

  def __init__(self, config: ml_collections.ConfigDict, mode: str = "train", *,
               mesh: Mesh | None = None, batch_axis: str = "data",
               state: dict[str, Any] | None = None, with_info: bool = False):
    self._process_index, self._process_count = jax.process_index(), jax.process_count()
    if mesh is None:
      mesh = Mesh(np.asarray(jax.devices()), (batch_axis,))
    if batch_axis not in mesh.axis_names:
      raise ValueError(f"batch_axis {batch_axis!r} not in mesh axes {mesh.axis_names}")
    if config.batch_size % mesh.shape[batch_axis]:
      raise ValueError(f"batch_size {config.batch_size} is not divisible by the "
                       f"{mesh.shape[batch_axis]} devices of mesh axis {batch_axis!r}")
    self._sharding = NamedSharding(mesh, PartitionSpec(batch_axis))
    self._global_batch = config.batch_size
    self._fingerprint = _fingerprint(config, mode, self._process_index, self._process_count)
    self._with_info = with_info
    self._pool = concurrent.futures.ThreadPoolExecutor(config.num_workers,
                                                       thread_name_prefix="rt1-data")
    self._batcher = build_batcher(config, mode, process_index=self._process_index,
                                  process_count=self._process_count, pool=self._pool)
    if state is not None:
      self._check_state(state)
      self._batcher.restore(state["batcher"])
    self._state = self._wrap_state(self._batcher.state())
    self._queue: queue.Queue = queue.Queue(maxsize=max(1, config.prefetch_batches))
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._produce, name="rt1-data-prefetch",
                                    daemon=True)
    self._thread.start()

  def _wrap_state(self, batcher_state: dict[str, Any]) -> dict[str, Any]:
    return {"version": _STATE_VERSION, "fingerprint": self._fingerprint,
            "batcher": batcher_state}

  def _check_state(self, state: dict[str, Any]) -> None:
    if state.get("version") != _STATE_VERSION:
      raise ValueError(f"pipeline state: expected version {_STATE_VERSION}, got "
                       f"{state.get('version')}")
    if state.get("fingerprint") != self._fingerprint:
      raise ValueError("pipeline state was saved with a different data config (or process "
                       f"layout): fingerprint {state.get('fingerprint')} != "
                       f"{self._fingerprint}")

  def _to_global(self, local: np.ndarray) -> jax.Array:
    global_shape = (self._global_batch, *local.shape[1:])
    return jax.make_array_from_process_local_data(self._sharding, local, global_shape)

  def _put(self, item: Any) -> bool:
    while not self._stop.is_set():
      try:
        self._queue.put(item, timeout=0.1)
        return True
      except queue.Full:
        continue
    return False

  def _produce(self) -> None:
    try:
      for batch, info in self._batcher:
        arrays = jax.tree_util.tree_map(self._to_global, batch)
        if not self._put((arrays, info, self._wrap_state(self._batcher.state()))):
          return
      self._put(StopIteration())
    except BaseException as e:  # re-raised in the consumer thread
      self._put(e)

  def __iter__(self) -> "DeviceIterator":
    return self

  def __next__(self) -> Any:
    if self._stop.is_set():
      raise StopIteration
    item = self._queue.get()
    if isinstance(item, BaseException):
      self.close()
      raise item
    arrays, info, self._state = item
    return (arrays, info) if self._with_info else arrays

  def state(self) -> dict[str, Any]:
    """Position after the last batch returned by ``next`` (JSON-serialisable)."""
    return self._state

  def close(self) -> None:
    """Stops the prefetch thread and worker pools. Idempotent."""
    if self._stop.is_set():
      return
    self._stop.set()
    self._thread.join()
    self._batcher.close()
    self._pool.shutdown(wait=True, cancel_futures=True)

  def __enter__(self) -> "DeviceIterator":
    return self

  def __exit__(self, *exc_info) -> None:
    self.close()


def make_train_iterator(config: ml_collections.ConfigDict, *, mesh: Mesh | None = None,
                        batch_axis: str = "data", state: dict[str, Any] | None = None,
                        with_info: bool = False) -> DeviceIterator:
  """Endless, shuffled, augmented training batches (resumable from ``state``)."""
  return DeviceIterator(config, "train", mesh=mesh, batch_axis=batch_axis, state=state,
                        with_info=with_info)


def make_eval_iterator(config: ml_collections.ConfigDict, *, mesh: Mesh | None = None,
                       batch_axis: str = "data", with_info: bool = False) -> DeviceIterator:
  """One pass over every dataset's eval split, in order, without augmentation or hold-out."""
  return DeviceIterator(config, "eval", mesh=mesh, batch_axis=batch_axis, with_info=with_info)
