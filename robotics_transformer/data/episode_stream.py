"""One dataset's training windows for one host, in a deterministic and resumable order.

Order: in epoch ``e`` the host's episodes are permuted with ``np.random.default_rng((seed,
stream_id, e))`` (random access, so the permutation is over episodes, not files) and cut into
*segments* of ``segment_episodes`` consecutive episodes. A segment's episodes are read, adapted,
validated, filtered (hold-out, adapter filter) and decoded + resized once per frame, all in the
worker pool; then every window of the segment (one per step) is listed and permuted with
``default_rng((seed, stream_id, e, s))``. Windows are handed out in that order; the next segment
is loaded in the background while the current one is consumed.

Resumable state: ``StreamState(epoch, segment, offset)`` = position after the last window taken.
Restoring it re-loads that one segment and skips ``offset`` window references (no decoding of
skipped segments), so a restarted run sees the identical sequence of windows.

Memory: about two segments of decoded frames, ``2 * segment_episodes * mean_steps * H * W * 3``
bytes (fractal at 256 x 320, 64 episodes: about 1.4 GB). Shuffling mixes windows within a
segment; raise ``segment_episodes`` for more mixing at the cost of memory.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
from collections.abc import Sequence

import numpy as np

from robotics_transformer.data import image_ops
from robotics_transformer.data.adapters import DatasetAdapter, EpisodeError
from robotics_transformer.data.holdout import InstructionHoldOut
from robotics_transformer.data.sources import EpisodeSource
from robotics_transformer.data.windows import DecodedEpisode

_log = logging.getLogger(__name__)
INVALID_EPISODE_POLICIES = ("raise", "skip")


@dataclasses.dataclass(frozen=True)
class StreamState:
  """Position in a stream: windows ``[0, offset)`` of segment ``segment`` of ``epoch`` are used."""

  epoch: int = 0
  segment: int = 0
  offset: int = 0


@dataclasses.dataclass(frozen=True)
class Segment:
  """Decoded episodes of one segment and its (shuffled) window list."""

  epoch: int
  index: int
  episodes: list[DecodedEpisode]
  episode_ids: list[int]  # EpisodeRef.index of each episode (for inspection)
  instructions: list[str]  # first-step instruction of each episode
  windows: np.ndarray  # int [M, 2]: (position in `episodes`, end step)


@dataclasses.dataclass(frozen=True)
class WindowRef:
  """One window to build: a segment, which window of it, and its augmentation seed."""

  segment: Segment
  position: int  # index into segment.windows
  stream_id: int

  @property
  def episode(self) -> DecodedEpisode:
    return self.segment.episodes[self.segment.windows[self.position, 0]]

  @property
  def end(self) -> int:
    return int(self.segment.windows[self.position, 1])

  @property
  def rng_key(self) -> tuple[int, ...]:
    return (self.stream_id, self.segment.epoch, self.segment.index, self.position)


class EpisodeStream:
  """Windows of one dataset (see the module docstring).

  Args:
    source: the host's episodes.
    adapter: maps the dataset into RT-1 episodes; its features are checked here.
    image_size: (height, width) frames are resized to.
    holdout: instructions whose episodes are dropped.
    seed, stream_id: determine the order (stream_id separates the datasets of a mixture).
    shuffle: permute episodes and windows; False keeps split order (evaluation).
    repeat: loop over epochs forever; False stops after one pass.
    segment_episodes: episodes per segment.
    pool: worker threads that read and decode episodes.
    invalid_episodes: "raise" (default) or "skip" (log a warning and drop the episode).
  """

  def __init__(self, source: EpisodeSource, adapter: DatasetAdapter, *,
               image_size: tuple[int, int], holdout: InstructionHoldOut, seed: int,
               stream_id: int, shuffle: bool, repeat: bool, segment_episodes: int,
               pool: concurrent.futures.ThreadPoolExecutor, invalid_episodes: str = "raise"):
    if invalid_episodes not in INVALID_EPISODE_POLICIES:
      raise ValueError(f"invalid_episodes: expected one of {INVALID_EPISODE_POLICIES}, got "
                       f"{invalid_episodes!r}")
    if segment_episodes < 1:
      raise ValueError(f"segment_episodes: expected >= 1, got {segment_episodes}")
    adapter.check_features(source.leaves, source.name)
    self.source = source
    self.adapter = adapter
    self._keys = adapter.source_paths()
    self._image_shape = source.leaves[adapter.key_map["image"]].shape
    self._image_size = tuple(image_size)
    self._holdout = holdout
    self._seed = seed
    self.stream_id = stream_id
    self._shuffle = shuffle
    self._repeat = repeat
    self._segment_episodes = segment_episodes
    self._pool = pool
    self._invalid = invalid_episodes
    self._loader = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="segments")
    self._pending: dict[tuple[int, int], concurrent.futures.Future] = {}
    self._segment: Segment | None = None
    self._epoch_has_windows = False
    self.state = StreamState()
    self.exhausted = False
    self.counts = {"episodes": 0, "held_out": 0, "filtered": 0, "invalid": 0}

  @property
  def num_segments(self) -> int:
    return -(-len(self.source) // self._segment_episodes)

  def restore(self, state: StreamState) -> None:
    """Continues from ``state`` (as saved from :attr:`state`)."""
    if not (0 <= state.segment < self.num_segments and state.epoch >= 0 and state.offset >= 0):
      raise ValueError(f"stream {self.source.name!r}: state {state} out of range "
                       f"({self.num_segments} segments)")
    for future in self._pending.values():
      future.cancel()
    self._pending.clear()
    self.state = state
    self._segment = None
    self.exhausted = False
    self._epoch_has_windows = state.segment > 0 or state.offset > 0

  def close(self) -> None:
    """Stops the background segment loading and closes the source's files; call it when
    ``pool`` runs none of this stream's reads (e.g. after the pool's shutdown)."""
    for future in self._pending.values():
      future.cancel()
    self._loader.shutdown(wait=True, cancel_futures=True)
    self.source.close()

  # --- loading -----------------------------------------------------------------------------

  def _episode_order(self, epoch: int) -> np.ndarray:
    if not self._shuffle:
      return np.arange(len(self.source))
    return np.random.default_rng((self._seed, self.stream_id, epoch)).permutation(
        len(self.source))

  def _load_episode(self, i: int) -> tuple[str, DecodedEpisode | None, str]:
    """Returns (outcome, episode, first instruction); outcome in counts' keys."""
    where = self.source.describe(i)
    try:
      raw = self.source.read(i, self._keys)
      if not self.adapter.keep(raw):
        return "filtered", None, ""
      episode = self.adapter.to_rt1(raw, where)
      if self._holdout.holds_out(episode.instructions):
        return "held_out", None, episode.instructions[0]
      height, width = self._image_size
      frames = np.stack([
          image_ops.resize_image(
              image_ops.decode_image(data, self._image_shape, f"{where}, step {t}"),
              height, width)
          for t, data in enumerate(episode.images)])
    except (EpisodeError, ValueError, KeyError, IOError) as e:
      if self._invalid == "raise":
        raise
      _log.warning("skipping invalid episode: %s", e)
      return "invalid", None, ""
    return "episodes", DecodedEpisode(frames, episode.embedding, episode.action,
                                      episode.is_last), episode.instructions[0]

  def _load_segment(self, epoch: int, segment: int) -> Segment:
    order = self._episode_order(epoch)
    ids = order[segment * self._segment_episodes:(segment + 1) * self._segment_episodes]
    results = list(self._pool.map(self._load_episode, ids.tolist()))
    episodes, episode_ids, instructions, windows = [], [], [], []
    for i, (outcome, episode, instruction) in zip(ids.tolist(), results):
      self.counts[outcome] += 1
      if episode is None:
        continue
      position = len(episodes)
      windows.append(np.stack([np.full(episode.num_steps, position),
                               np.arange(episode.num_steps)], axis=1))
      episodes.append(episode)
      episode_ids.append(self.source.episodes[i].index)
      instructions.append(instruction)
    windows = np.concatenate(windows) if windows else np.zeros((0, 2), np.int64)
    if self._shuffle:
      windows = windows[np.random.default_rng(
          (self._seed, self.stream_id, epoch, segment)).permutation(len(windows))]
    return Segment(epoch, segment, episodes, episode_ids, instructions, windows)

  def _next_position(self, epoch: int, segment: int) -> tuple[int, int] | None:
    if segment + 1 < self.num_segments:
      return epoch, segment + 1
    return (epoch + 1, 0) if self._repeat else None

  def _get_segment(self, epoch: int, segment: int) -> Segment:
    key = (epoch, segment)
    future = self._pending.pop(key, None)
    if future is None:
      future = self._loader.submit(self._load_segment, epoch, segment)
    following = self._next_position(epoch, segment)
    if following is not None and following not in self._pending:
      self._pending[following] = self._loader.submit(self._load_segment, *following)
    return future.result()

  # --- windows -----------------------------------------------------------------------------

  def take(self, count: int) -> list[WindowRef]:
    """The next ``count`` windows (fewer only when a non-repeating stream runs out)."""
    refs: list[WindowRef] = []
    while len(refs) < count and not self.exhausted:
      state = self.state
      if self._segment is None or (self._segment.epoch, self._segment.index) != (
          state.epoch, state.segment):
        self._segment = self._get_segment(state.epoch, state.segment)
      segment = self._segment
      available = len(segment.windows) - state.offset
      if available > 0:
        self._epoch_has_windows = True
        n = min(available, count - len(refs))
        refs.extend(WindowRef(segment, state.offset + j, self.stream_id) for j in range(n))
        self.state = dataclasses.replace(state, offset=state.offset + n)
        if n < available:
          continue
      following = self._next_position(state.epoch, state.segment)
      if following is None:
        self.exhausted = True
      else:
        if following[0] != state.epoch:
          if not self._epoch_has_windows:
            raise EpisodeError(
                f"dataset {self.source.name!r} split {self.source.split!r}: no windows left "
                f"after filtering ({self.counts})")
          self._epoch_has_windows = False
        self.state = StreamState(following[0], following[1], 0)
    return refs

  def describe_refs(self, refs: Sequence[WindowRef]) -> dict[str, list]:
    """Episode index (in its split), end step and instruction of each window (inspection)."""
    episode_ids, steps, instructions = [], [], []
    for ref in refs:
      position = int(ref.segment.windows[ref.position, 0])
      episode_ids.append(ref.segment.episode_ids[position])
      steps.append(ref.end)
      instructions.append(ref.segment.instructions[position])
    return {"episode": episode_ids, "step": steps, "instruction": instructions}
