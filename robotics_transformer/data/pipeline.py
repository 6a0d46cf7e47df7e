"""The RT-1 training input pipeline: RLDS datasets -> sharded, prefetched global ``jax.Array``s.

Stages (per host): :class:`~robotics_transformer.data.sources.EpisodeSource` (local TFDS
folder, split by episode, this host's share) -> adapter (RT-1 keys, validation) -> hold-out
filter -> decode + resize once per frame -> windows of ``time_sequence_length`` ending at every
step, shuffled within segments (:mod:`~robotics_transformer.data.episode_stream`) -> weighted
mixture, per-window augmentation, numpy batches (:mod:`~robotics_transformer.data.batching`)
-> a background thread placing each batch on the devices of a ``jax.sharding.Mesh`` as global
arrays sharded along ``batch_axis`` (``jax.make_array_from_process_local_data``) -> a queue of
``prefetch_batches``.

Batches are ``specs.Batch`` (checked by ``specs.check_batch``)::

    {"observation": {"image": uint8[B, T, H, W, 3], "natural_language_embedding": f32[B, T, 512]},
     "action": {key: [B, T, dim]}, "pad_mask": bool[B, T], "loss_mask": f32[B]}

Multi-host: the data are split into ``K = data.num_shards`` shards (0: one per process), shard
``k`` reading episodes ``i % K == k`` of every split and building ``batch_size / K`` windows per
step with its own draws; process ``p`` of ``P`` runs the contiguous shards
``p * K / P ... (p + 1) * K / P - 1`` and the global batch is the shards' windows in shard order.
So the global batches depend on ``K`` but not on how many processes run the shards: one process
with ``num_shards=2`` yields the batches of two processes with one shard each, and every episode
is read by exactly one process.

Resuming: ``iterator.state()`` is a small JSON-serialisable dict describing the position after
the last batch returned by ``next``. Save it with the checkpoint and pass it back as
``make_train_iterator(config, state=...)``: the restarted iterator yields exactly the batches
the uninterrupted one would have (same order, same augmentation; independent of num_workers
and prefetch_batches). The state records, per shard, a fingerprint of the order-relevant config
(datasets by ``<name>/<version>``, splits, weights, seed, batch size, window, image size,
segmenting, hold-out, augmentation, shard index and count); restoring into a different one
raises. A multi-process run saves :meth:`DeviceIterator.global_state` (every process's shards,
gathered: a collective). Restored with ``num_shards=0`` (automatic), the saved shard count is
kept when the processes can split it evenly (a 2-process checkpoint continues its exact order
on 1 process); otherwise (1 shard over 2 processes) the order restarts with a warning.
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
from absl import logging
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from robotics_transformer import multihost
from robotics_transformer.data import adapters as adapters_lib
from robotics_transformer.data import validation
from robotics_transformer.data.batching import Augmentation, WindowBatcher
from robotics_transformer.data.episode_stream import EpisodeStream
from robotics_transformer.data.holdout import InstructionHoldOut
from robotics_transformer.data.sources import EpisodeSource

MODES = ("train", "eval")
_STATE_VERSION = 2  # 2: per-shard states; version 1 (one process, no shards) is read too


def _dataset_adapter(dataset_cfg: ml_collections.ConfigDict,
                     action_bounds: str = "raise") -> adapters_lib.DatasetAdapter:
  adapter = adapters_lib.get_adapter(dataset_cfg.adapter)
  changes: dict[str, Any] = {}
  if action_bounds != adapter.action_bounds:
    changes["action_bounds"] = action_bounds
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


def process_shards(num_shards: int, process_index: int, process_count: int) -> range:
  """The data shards process ``process_index`` of ``process_count`` runs (module docstring);
  ``num_shards`` 0 means one per process."""
  num_shards = num_shards or process_count
  if num_shards < 1 or num_shards % process_count:
    raise ValueError(f"data.num_shards: expected 0 or a positive multiple of the "
                     f"{process_count} processes, got {num_shards}")
  per_process = num_shards // process_count
  return range(process_index * per_process, (process_index + 1) * per_process)


def _source(config: ml_collections.ConfigDict, dataset_cfg: ml_collections.ConfigDict,
            training: bool, process_index: int, process_count: int) -> EpisodeSource:
  return EpisodeSource(
      dataset_cfg.dataset, dataset_cfg.train_split if training else dataset_cfg.eval_split,
      data_dir=dataset_cfg.data_dir or config.data_dir, process_index=process_index,
      process_count=process_count)


def validate_data(config: ml_collections.ConfigDict, modes: tuple[str, ...] = MODES, *,
                  process_index: int = 0, process_count: int = 1
                  ) -> list[validation.ValidationReport]:
  """Reads and checks every episode this host will read in ``modes`` once, before training
  (:mod:`robotics_transformer.data.validation`; a split shared by both modes is read once):
  one report per (split, data shard of this host).

  Invalid episodes raise one ``EpisodeError`` listing them when ``config.invalid_episodes``
  is "raise"; with "skip" they are logged (training drops them when it reads them).
  """
  if not config.datasets:
    raise ValueError("config.datasets is empty")
  # This host reads the episodes of its data shards (``process_shards``), not episode
  # i % process_count == process_index, whenever data.num_shards is not the process count.
  num_shards = config.get("num_shards", 0) or process_count
  shards = process_shards(num_shards, process_index, process_count)
  reports, seen, sources = [], set(), []
  try:
    with concurrent.futures.ThreadPoolExecutor(config.num_workers,
                                               thread_name_prefix="rt1-validate") as pool:
      for mode in modes:
        for _, dataset_cfg in sorted(config.datasets.items()):
          adapter = _dataset_adapter(dataset_cfg, config.get("action_bounds", "raise"))
          for shard in shards:
            source = _source(config, dataset_cfg, mode == "train", shard, num_shards)
            sources.append(source)
            key = (source.dataset_dir, source.split, dataset_cfg.adapter, shard)
            if key in seen:
              continue
            seen.add(key)
            reports.append(validation.validate_source(source, adapter, pool))
            logging.info("validated %s", reports[-1].summary())
  finally:  # after the pool's shutdown: no read is running
    for source in sources:
      source.close()
  error = validation.invalid_error(reports)
  if error is not None:
    if config.invalid_episodes == "raise":
      raise error
    logging.warning("%s episodes will be skipped (data.invalid_episodes='skip'): %s",
                    sum(len(r.invalid) for r in reports), error)
  return reports


def build_batcher(config: ml_collections.ConfigDict, mode: str = "train", *,
                  process_index: int = 0, process_count: int = 1,
                  pool: concurrent.futures.ThreadPoolExecutor) -> WindowBatcher:
  """The numpy stage of the pipeline for data shard ``process_index`` of ``process_count``
  (no devices involved): its episodes, ``batch_size / process_count`` windows per batch."""
  if mode not in MODES:
    raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
  if not config.datasets:
    raise ValueError("config.datasets is empty")
  if config.batch_size % process_count:
    raise ValueError(f"batch_size {config.batch_size} is not divisible by the "
                     f"{process_count} data shards (data.num_shards; 0: one per process)")
  training = mode == "train"
  holdout = InstructionHoldOut(config.held_out_instructions if training else ())
  streams, weights = [], []
  for stream_id, (label, dataset_cfg) in enumerate(sorted(config.datasets.items())):
    source = _source(config, dataset_cfg, training, process_index, process_count)
    streams.append(EpisodeStream(
        source, _dataset_adapter(dataset_cfg, config.get("action_bounds", "raise")),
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


def _concat_shards(items: list[tuple[dict[str, Any], dict[str, np.ndarray]]]
                   ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
  """One process-local batch from its shards' (batch, info) pairs, in shard order."""
  if len(items) == 1:
    return items[0]
  batches, infos = zip(*items)
  return (jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *batches),
          {key: np.concatenate([info[key] for info in infos]) for key in infos[0]})


def _shard_states(state: dict[str, Any]) -> tuple[int, dict[str, Any]]:
  """(shard count, {str(shard): {"fingerprint", "batcher"}}) of a saved state (v1 or v2)."""
  version = state.get("version")
  if version == 1:
    return 1, {"0": {"fingerprint": state.get("fingerprint"), "batcher": state["batcher"]}}
  if version != _STATE_VERSION:
    raise ValueError(f"pipeline state: expected version 1 or {_STATE_VERSION}, got {version}")
  return int(state["num_shards"]), dict(state["shards"])


class DeviceIterator:
  """Iterator of global ``jax.Array`` batches, prefetched by a background thread.

  ``next(it)`` returns the batch dict; :meth:`state` the position after it (this process's
  shards), :meth:`global_state` that of every process; :meth:`close` stops the threads (also on
  ``with`` exit). ``with_info=True`` makes ``next`` return ``(batch, info)`` where ``info``
  (host numpy, this process's windows) names each window's dataset, episode, end step,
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
    num_shards, saved = self._resolve_shards(config, state)
    shards = process_shards(num_shards, self._process_index, self._process_count)
    if mode == "eval" and num_shards > 1 and config.eval_num_batches is None:
      raise ValueError(f"data.eval_num_batches must be set with {num_shards} data shards (each "
                       "shard, and so each process, must yield the same number of batches)")
    self._num_shards = num_shards
    self._sharding = NamedSharding(mesh, PartitionSpec(batch_axis))
    self._global_batch = config.batch_size
    self._fingerprints = {str(k): _fingerprint(config, mode, k, num_shards) for k in shards}
    self._with_info = with_info
    self._pool = concurrent.futures.ThreadPoolExecutor(config.num_workers,
                                                       thread_name_prefix="rt1-data")
    self._batchers = {str(k): build_batcher(config, mode, process_index=k,
                                            process_count=num_shards, pool=self._pool)
                      for k in shards}
    if saved is not None:
      for key, batcher in self._batchers.items():
        batcher.restore(self._checked_shard_state(saved, key))
    self._state = self._wrap_state()
    self._queue: queue.Queue = queue.Queue(maxsize=max(1, config.prefetch_batches))
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._produce, name="rt1-data-prefetch",
                                    daemon=True)
    self._thread.start()

  def _resolve_shards(self, config: ml_collections.ConfigDict, state: dict[str, Any] | None
                      ) -> tuple[int, dict[str, Any] | None]:
    """(shard count, saved shard states or None) for ``config`` and a checkpoint's ``state``."""
    wanted = int(config.num_shards)
    if state is None:
      return wanted or self._process_count, None
    saved_count, saved = _shard_states(state)
    if wanted and wanted != saved_count:
      raise ValueError(f"pipeline state was saved with {saved_count} data shards, "
                       f"data.num_shards is {wanted}")
    if saved_count % self._process_count:
      logging.warning(
          "the checkpoint's data order has %d shard(s), which %d processes cannot split "
          "evenly: the data order restarts (%d shards). Set data.num_shards to a multiple of "
          "every process count a run may use to keep the order.", saved_count,
          self._process_count, self._process_count)
      return self._process_count, None
    return saved_count, saved

  def _checked_shard_state(self, saved: dict[str, Any], key: str) -> dict[str, Any]:
    if key not in saved:
      raise ValueError(f"pipeline state has no data shard {key} (shards: {sorted(saved)})")
    if saved[key].get("fingerprint") != self._fingerprints[key]:
      raise ValueError("pipeline state was saved with a different data config (or shard "
                       f"layout): shard {key} fingerprint {saved[key].get('fingerprint')} != "
                       f"{self._fingerprints[key]}")
    return saved[key]["batcher"]

  def _wrap_state(self) -> dict[str, Any]:
    return {"version": _STATE_VERSION, "num_shards": self._num_shards,
            "shards": {key: {"fingerprint": self._fingerprints[key], "batcher": b.state()}
                       for key, b in self._batchers.items()}}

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
      for items in zip(*self._batchers.values()):
        batch, info = _concat_shards(list(items))
        arrays = jax.tree_util.tree_map(self._to_global, batch)
        if not self._put((arrays, info, self._wrap_state())):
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
    """Position after the last batch returned by ``next``, of this process's shards
    (JSON-serialisable)."""
    return self._state

  def global_state(self) -> dict[str, Any]:
    """:meth:`state` with the shards of every process (a collective: every process calls it
    at the same step; what a checkpoint saves)."""
    shards: dict[str, Any] = {}
    for state in multihost.allgather_json(self._state):
      shards.update(state["shards"])
    return {**self._state, "shards": dict(sorted(shards.items(), key=lambda kv: int(kv[0])))}

  def close(self) -> None:
    """Stops the prefetch thread and worker pools. Idempotent."""
    if self._stop.is_set():
      return
    self._stop.set()
    self._thread.join()
    # The pool first: the streams close their files, which no read may be using then.
    self._pool.shutdown(wait=True, cancel_futures=True)
    for batcher in self._batchers.values():
      batcher.close()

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
