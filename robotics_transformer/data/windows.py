"""Episodes -> training windows of T frames ending at every step (pure numpy).

An episode of N steps gives N windows; window ``t`` holds frames ``t - T + 1 .. t`` and the
actions of those frames as targets (RT-1 predicts the action of every frame in its window).

Start of episode: frames before step 0 are padding, marked ``pad_mask = False``. The default
padding (``"zeros"``) matches the released policy, whose state starts with all-zero images:
padded frames get a zero image, the episode's first embedding, zero float actions and
``terminate_episode`` = "continue" (a valid one-hot for the action tokenizer).
``"repeat_first"`` (as Octo) repeats frame 0 (image, embedding, action) instead.

Loss mask: 1, or with ``mask_last_step`` (the original ``SequenceAgent``, which drops the
windows whose step is the last of an episode) 0 for the window ending on ``is_last``. That step
carries the episode's only ``terminate_episode`` = terminate label (the scripted experts'
demos and fractal's), so with the original mask a policy never sees "terminate" in its loss;
the data config's default keeps it (``mask_last_step=False``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from robotics_transformer.data.adapters import RT1_ACTION_SPEC

PADDINGS = ("zeros", "repeat_first")
_CONTINUE = np.array([0, 1, 0], np.int32)


@dataclasses.dataclass(frozen=True)
class DecodedEpisode:
  """An RT-1 episode with decoded (and resized) frames."""

  frames: np.ndarray  # uint8 [N, H, W, 3]
  embedding: np.ndarray  # float32 [N, 512]
  action: dict[str, np.ndarray]  # [N, dim]
  is_last: np.ndarray  # bool [N]

  @property
  def num_steps(self) -> int:
    return self.frames.shape[0]


def window_frame_indices(end: int, length: int) -> tuple[np.ndarray, np.ndarray]:
  """Frame indices of the window ending at ``end`` (clamped to 0) and its pad mask."""
  steps = np.arange(end - length + 1, end + 1)
  return np.maximum(steps, 0), steps >= 0


def loss_mask(is_last: np.ndarray, mask_last_step: bool = True) -> np.ndarray:
  """float32 [N]: the loss weight of the window ending at each step (0 on ``is_last`` when
  ``mask_last_step``, as the original; else 1 everywhere)."""
  is_last = np.asarray(is_last, bool)
  if not mask_last_step:
    return np.ones(is_last.shape, np.float32)
  return (~is_last).astype(np.float32)


def window_buffers(leading: tuple[int, ...], length: int, frame_shape: tuple[int, ...],
                   embedding_size: int) -> dict:
  """Uninitialised arrays for windows with leading dims ``leading`` (e.g. (B,) for a batch)."""
  return {
      "observation": {
          "image": np.empty((*leading, length, *frame_shape), np.uint8),
          "natural_language_embedding": np.empty((*leading, length, embedding_size),
                                                 np.float32),
      },
      "action": {k: np.empty((*leading, length, *s.shape), s.dtype)
                 for k, s in RT1_ACTION_SPEC.items()},
      "pad_mask": np.empty((*leading, length), bool),
      "loss_mask": np.empty(leading, np.float32),
  }


def write_window(episode: DecodedEpisode, end: int, length: int, padding: str,
                 out: dict, row: int | tuple[int, ...] = (), mask_last_step: bool = True
                 ) -> None:
  """Writes the window ending at step ``end`` into ``out[...][row]`` (see :func:`make_window`;
  ``mask_last_step`` as :func:`loss_mask`).

  Frames are copied once, straight from the episode into ``out`` (a :func:`window_buffers`
  dict, e.g. a whole batch).
  """
  if padding not in PADDINGS:
    raise ValueError(f"padding: expected one of {PADDINGS}, got {padding!r}")
  if not 0 <= end < episode.num_steps:
    raise IndexError(f"end step {end} outside episode of {episode.num_steps} steps")
  index, pad_mask = window_frame_indices(end, length)
  padded = ~pad_mask
  image = out["observation"]["image"][row]
  np.take(episode.frames, index, axis=0, out=image)
  np.take(episode.embedding, index, axis=0,
          out=out["observation"]["natural_language_embedding"][row])
  for key, value in episode.action.items():
    target = out["action"][key][row]
    np.take(value, index, axis=0, out=target)
    if padding == "zeros" and padded.any():
      target[padded] = _CONTINUE if RT1_ACTION_SPEC[key].is_discrete else 0
  if padding == "zeros" and padded.any():
    image[padded] = 0
  out["pad_mask"][row] = pad_mask
  out["loss_mask"][row] = loss_mask(episode.is_last, mask_last_step)[end]


def make_window(episode: DecodedEpisode, end: int, length: int,
                padding: str = "zeros", mask_last_step: bool = True) -> dict:
  """The training example of the window ending at step ``end``.

  Returns ``{"observation": {"image": uint8[T, H, W, 3], "natural_language_embedding":
  f32[T, 512]}, "action": {key: [T, dim]}, "pad_mask": bool[T], "loss_mask": f32[]}``.
  """
  out = window_buffers((), length, episode.frames.shape[1:], episode.embedding.shape[-1])
  write_window(episode, end, length, padding, out, mask_last_step=mask_last_step)
  return out
