"""Mixing window streams by weight, per-window augmentation, and numpy batch assembly.

Mixture: for host batch ``b`` every slot draws its dataset with
``default_rng((seed, MIX_TAG, process_index, b)).choice(len(streams), p=weights)``; each stream
then hands out its next windows in its own order. Proportions are exact in expectation and the
draw depends only on (seed, host, batch index), so batches are reproducible and resumable.
Evaluation (``sequential=True``) instead reads stream 0 to its end, then stream 1, ...; the last
partial batch is filled with copies of its last window that carry ``loss_mask`` 0 (and
``is_padding`` in the batch info), and with ``num_batches`` set every host yields exactly that
many batches (needed when hosts must run the same number of eval steps).

Augmentation draws come from ``default_rng((seed, AUG_TAG, stream, epoch, segment, window))``,
so a window is augmented identically whichever worker thread builds it.

State (:meth:`WindowBatcher.state`): the batch index and every stream's ``StreamState``; a
JSON-serialisable dict.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from robotics_transformer.data import image_ops
from robotics_transformer.data.episode_stream import EpisodeStream, StreamState, WindowRef
from robotics_transformer.data.windows import window_buffers, write_window

MIX_TAG = 1
AUG_TAG = 2


@dataclasses.dataclass(frozen=True)
class Augmentation:
  """Per-window training augmentation (all off = the evaluation path)."""

  crop: bool = False  # the original pad-then-crop (an alternative to the in-network crop)
  photometric: bool = False
  brightness: float = 0.1  # shift drawn in [-brightness, brightness] (fraction of 255)
  contrast: float = 0.1  # factor drawn in [1 - contrast, 1 + contrast]
  saturation: float = 0.1  # factor drawn in [1 - saturation, 1 + saturation]

  def apply(self, frames: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Augments uint8 [T, H, W, 3] with one draw for all T frames."""
    if self.crop:
      padding = image_ops.crop_padding(*frames.shape[1:3])
      offset = (int(rng.integers(0, 2 * padding[0] + 1)),
                int(rng.integers(0, 2 * padding[1] + 1)))
      frames = image_ops.pad_then_crop(frames, offset, padding)
    if self.photometric:
      frames = image_ops.photometric_augment(
          frames, brightness=rng.uniform(-self.brightness, self.brightness),
          contrast=rng.uniform(1 - self.contrast, 1 + self.contrast),
          saturation=rng.uniform(1 - self.saturation, 1 + self.saturation))
    return frames


class WindowBatcher:
  """Numpy batches of one host: ``next(batcher) -> (batch, info)`` (see the module docstring).

  Args:
    streams: one :class:`EpisodeStream` per dataset.
    weights: sampling weight per stream (normalised here); ignored when ``sequential``.
    batch_size: windows per host batch.
    window: frames per window (``time_sequence_length``).
    padding: start-of-episode padding, see :mod:`robotics_transformer.data.windows`.
    mask_last_step: loss mask 0 for windows ending on ``is_last`` (the original; see
      :mod:`robotics_transformer.data.windows`).
    augmentation: per-window augmentation.
    seed, process_index: determine the mixture and augmentation draws.
    pool: worker threads that build windows.
    sequential: evaluation order (streams one after the other, finite).
    num_batches: with ``sequential``, yield exactly this many batches (padding if needed).
  """

  def __init__(self, streams: Sequence[EpisodeStream], weights: Sequence[float], *,
               batch_size: int, window: int, padding: str, augmentation: Augmentation,
               seed: int, process_index: int, pool: concurrent.futures.ThreadPoolExecutor,
               sequential: bool = False, num_batches: int | None = None,
               mask_last_step: bool = True):
    weights = np.asarray(weights, np.float64)
    if len(streams) == 0 or len(weights) != len(streams):
      raise ValueError(f"expected one weight per stream, got {len(weights)} weights for "
                       f"{len(streams)} streams")
    if not sequential and (np.any(weights < 0) or not np.isfinite(weights).all() or
                           weights.sum() <= 0):
      raise ValueError(f"weights: expected non-negative with a positive sum, got "
                       f"{weights.tolist()}")
    if batch_size < 1 or window < 1:
      raise ValueError(f"batch_size and window must be >= 1, got {batch_size}, {window}")
    self._streams = list(streams)
    self._probabilities = weights / weights.sum() if not sequential else weights
    self._batch_size = batch_size
    self._window = window
    self._padding = padding
    self._mask_last_step = mask_last_step
    self._augmentation = augmentation
    self._seed = seed
    self._process_index = process_index
    self._pool = pool
    self._sequential = sequential
    self._num_batches = num_batches
    self._batch_index = 0
    self._last_ref: tuple[int, WindowRef] | None = None

  def __iter__(self) -> "WindowBatcher":
    return self

  def close(self) -> None:
    """Stops the streams' background segment loading and closes their files (call it when
    ``pool`` runs none of their reads, e.g. after its shutdown)."""
    for stream in self._streams:
      stream.close()

  def state(self) -> dict[str, Any]:
    """Position after the last batch returned (JSON-serialisable)."""
    return {"batch_index": self._batch_index,
            "streams": [dataclasses.asdict(s.state) for s in self._streams],
            "exhausted": [s.exhausted for s in self._streams]}

  def restore(self, state: dict[str, Any]) -> None:
    """Continues after the batch at which ``state`` was taken."""
    if len(state["streams"]) != len(self._streams):
      raise ValueError(f"state has {len(state['streams'])} streams, the pipeline "
                       f"{len(self._streams)}")
    self._batch_index = int(state["batch_index"])
    for stream, stream_state, exhausted in zip(self._streams, state["streams"],
                                               state["exhausted"]):
      stream.restore(StreamState(**stream_state))
      stream.exhausted = bool(exhausted)

  def _take(self) -> list[tuple[int, WindowRef]]:
    if self._sequential:
      refs: list[tuple[int, WindowRef]] = []
      for d, stream in enumerate(self._streams):
        if len(refs) < self._batch_size:
          refs.extend((d, ref) for ref in stream.take(self._batch_size - len(refs)))
      return refs
    rng = np.random.default_rng((self._seed, MIX_TAG, self._process_index, self._batch_index))
    slots = rng.choice(len(self._streams), size=self._batch_size, p=self._probabilities)
    taken = {}
    for d in np.unique(slots).tolist():
      refs = self._streams[d].take(int(np.sum(slots == d)))
      if len(refs) < np.sum(slots == d):
        raise RuntimeError(f"stream {self._streams[d].source.name!r} ran out of windows; "
                           "weighted mixing needs repeating streams")
      taken[d] = iter(refs)
    return [(int(d), next(taken[int(d)])) for d in slots]

  def _build(self, batch: dict[str, Any], row: int, ref: WindowRef, is_padding: bool) -> None:
    write_window(ref.episode, ref.end, self._window, self._padding, batch, row,
                 self._mask_last_step)
    image = batch["observation"]["image"][row]
    if self._augmentation.crop or self._augmentation.photometric:
      rng = np.random.default_rng((self._seed, AUG_TAG, *ref.rng_key))
      image[...] = self._augmentation.apply(image, rng)
    if is_padding:
      batch["loss_mask"][row] = 0.0

  def __next__(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if self._num_batches is not None and self._batch_index >= self._num_batches:
      raise StopIteration
    refs = self._take()
    if not refs and (self._num_batches is None or self._last_ref is None):
      raise StopIteration
    items = [(d, ref, False) for d, ref in refs]
    if items:
      self._last_ref = items[-1][:2]
    items += [(*self._last_ref, True)] * (self._batch_size - len(items))
    first = items[0][1].episode
    batch = window_buffers((self._batch_size,), self._window, first.frames.shape[1:],
                           first.embedding.shape[-1])
    list(self._pool.map(lambda args: self._build(batch, *args),
                        [(row, ref, pad) for row, (_, ref, pad) in enumerate(items)]))
    info: dict[str, np.ndarray] = {"dataset": np.array([d for d, _, _ in items]),
                                   "is_padding": np.array([p for _, _, p in items])}
    described = [self._streams[d].describe_refs([ref]) for d, ref, _ in items]
    for key in ("episode", "step", "instruction"):
      info[key] = np.array([x[key][0] for x in described])
    self._batch_index += 1
    return batch, info
