"""Synthetic fractal-schema episodes: valid for the writer, deterministic, realistic JPEG size;
a written set resumed to the bytes of a fresh write, a finished one not generated again."""

import io
import os

import numpy as np
from PIL import Image

from robotics_transformer import specs
from robotics_transformer.data import rlds_writer, synthetic


def test_episode_is_valid_and_within_action_bounds():
  steps = synthetic.synthetic_episode(np.random.default_rng(0), 5, (8, 10, 3))
  rlds_writer.validate_episode_steps(steps, (8, 10, 3))  # raises if not
  for key, spec in specs.rt1_action_spec().items():
    value = steps["action"][key]
    assert np.all(value >= spec.minimum) and np.all(value <= spec.maximum), key
  assert steps["action"]["terminate_episode"][:, 0].tolist() == [0, 0, 0, 0, 1]


def test_episodes_are_deterministic_from_the_seed():
  a = list(synthetic.synthetic_episodes(num_episodes=2, steps_per_episode=(2, 4),
                                        image_shape=(8, 10, 3), seed=1))
  b = list(synthetic.synthetic_episodes(num_episodes=2, steps_per_episode=(2, 4),
                                        image_shape=(8, 10, 3), seed=1))
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x["observation"]["image"], y["observation"]["image"])
    np.testing.assert_array_equal(x["action"]["world_vector"], y["action"]["world_vector"])


def test_full_size_jpeg_is_camera_like():
  frames = synthetic.synthetic_image_sequence(np.random.default_rng(0), 1, (256, 320, 3))
  buffer = io.BytesIO()
  Image.fromarray(frames[0]).save(buffer, format="JPEG", quality=95)
  # Real 256 x 320 camera frames are tens of kB; white noise would be ~200 kB.
  assert 5_000 < len(buffer.getvalue()) < 80_000


def _shard_bytes(folder):
  return {f: open(os.path.join(folder, f), "rb").read() for f in sorted(os.listdir(folder))
          if ".tfrecord-" in f}


def test_a_partial_set_resumes_and_a_finished_one_is_not_generated_again(tmp_path,
                                                                         monkeypatch):
  kwargs = dict(steps_per_episode=(2, 4), image_shape=(8, 10, 3), seed=1,
                episodes_per_shard=2)
  fresh = synthetic.write_synthetic_dataset(tmp_path / "a", "toy", num_episodes=6, **kwargs)
  resumed = synthetic.write_synthetic_dataset(tmp_path / "b", "toy", num_episodes=4, **kwargs)
  synthetic.write_synthetic_dataset(tmp_path / "b", "toy", num_episodes=6, **kwargs)
  assert len(_shard_bytes(fresh)) == 3 and _shard_bytes(resumed) == _shard_bytes(fresh)

  def refuse(**_):
    raise AssertionError("a finished set's episodes were generated again")

  monkeypatch.setattr(synthetic, "synthetic_episodes", refuse)
  before = _shard_bytes(fresh)
  assert synthetic.write_synthetic_dataset(tmp_path / "a", "toy", num_episodes=6,
                                           **kwargs) == fresh
  assert _shard_bytes(fresh) == before
