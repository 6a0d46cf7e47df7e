"""Windows: alignment with the episode's steps, start padding, loss mask (hand-computed)."""

import numpy as np
import pytest

from robotics_transformer.data import windows
from robotics_transformer.data.adapters import RT1_ACTION_SPEC


def _episode(num_steps):
  frames = (np.arange(num_steps, dtype=np.uint8)[:, None, None, None] + 1) * np.ones(
      (1, 2, 3, 3), np.uint8)
  action = {k: np.arange(num_steps, dtype=np.float32)[:, None] * np.ones(s.shape, np.float32) + 1
            for k, s in RT1_ACTION_SPEC.items() if not s.is_discrete}
  action["terminate_episode"] = np.eye(3, dtype=np.int32)[[1] * (num_steps - 1) + [0]]
  embedding = np.arange(num_steps, dtype=np.float32)[:, None] * np.ones((1, 512), np.float32)
  return windows.DecodedEpisode(frames, embedding, action, np.arange(num_steps) == num_steps - 1)


def test_window_in_the_middle_holds_steps_t_minus_5_to_t():
  example = windows.make_window(_episode(10), end=7, length=6)
  assert example["pad_mask"].all()
  assert example["observation"]["image"][:, 0, 0, 0].tolist() == [3, 4, 5, 6, 7, 8]
  assert example["action"]["world_vector"][:, 0].tolist() == [3, 4, 5, 6, 7, 8]
  assert example["observation"]["natural_language_embedding"][:, 0].tolist() == [2, 3, 4, 5, 6, 7]
  assert example["loss_mask"] == 1.0


def test_start_of_episode_zero_padding():
  example = windows.make_window(_episode(10), end=1, length=6)
  assert example["pad_mask"].tolist() == [False] * 4 + [True] * 2
  assert example["observation"]["image"][:, 0, 0, 0].tolist() == [0, 0, 0, 0, 1, 2]
  assert example["action"]["world_vector"][:, 0].tolist() == [0, 0, 0, 0, 1, 2]
  assert example["action"]["terminate_episode"][:4].tolist() == [[0, 1, 0]] * 4
  # Padded frames carry the episode's (first) embedding.
  assert example["observation"]["natural_language_embedding"][:, 0].tolist() == [0] * 5 + [1]


def test_start_of_episode_repeat_first():
  example = windows.make_window(_episode(10), end=0, length=3, padding="repeat_first")
  assert example["pad_mask"].tolist() == [False, False, True]
  assert example["observation"]["image"][:, 0, 0, 0].tolist() == [1, 1, 1]
  assert example["action"]["world_vector"][:, 0].tolist() == [1, 1, 1]


def test_loss_mask_drops_the_window_ending_on_the_last_step():
  episode = _episode(4)
  assert [float(windows.make_window(episode, t, 6)["loss_mask"]) for t in range(4)] == [
      1, 1, 1, 0]
  assert windows.loss_mask(np.array([False, False, True])).tolist() == [1, 1, 0]


def test_loss_mask_keeps_the_last_step_and_its_terminate_label():
  episode = _episode(4)
  examples = [windows.make_window(episode, t, 6, mask_last_step=False) for t in range(4)]
  assert [float(e["loss_mask"]) for e in examples] == [1, 1, 1, 1]
  # The only "terminate" label (class 0) sits on the last frame of the last window.
  assert examples[-1]["action"]["terminate_episode"][-1].tolist() == [1, 0, 0]
  assert windows.loss_mask(np.array([False, True]), mask_last_step=False).tolist() == [1, 1]


def test_episode_shorter_than_window():
  example = windows.make_window(_episode(2), end=1, length=6)
  assert example["pad_mask"].sum() == 2
  assert example["observation"]["image"].shape == (6, 2, 3, 3)


def test_bad_arguments():
  with pytest.raises(IndexError):
    windows.make_window(_episode(3), end=3, length=6)
  with pytest.raises(ValueError, match="padding"):
    windows.make_window(_episode(3), end=0, length=6, padding="mirror")
