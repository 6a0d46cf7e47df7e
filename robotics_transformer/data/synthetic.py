"""Synthetic episodes in the fractal schema, for tests and benchmarks (no real data needed).

Images are smooth colour gradients plus a moving square and mild noise, so that their JPEG size
is close to that of real camera frames (a white-noise image would be several times larger).
Actions are uniform within the RT-1 action bounds; ``terminate_episode`` is "continue" (index 1)
except at the last step, which is "terminate" (index 0), as in fractal.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
from tqdm import tqdm

from robotics_transformer import specs
from robotics_transformer.data import fractal_schema
from robotics_transformer.data import rlds_writer, storage


def synthetic_image_sequence(rng: np.random.Generator, num_steps: int,
                             image_shape: tuple[int, int, int]) -> np.ndarray:
  """uint8 [num_steps, H, W, 3]: a per-episode colour gradient with a square moving over it."""
  height, width, _ = fractal_schema.check_image_shape(image_shape)
  ys = np.linspace(0.0, 1.0, height, dtype=np.float32)[:, None, None]
  xs = np.linspace(0.0, 1.0, width, dtype=np.float32)[None, :, None]
  base_colour, dx, dy = rng.uniform(0, 1, (3, 3)).astype(np.float32)
  background = 255.0 * np.clip(base_colour * 0.6 + 0.4 * (dx * xs + dy * ys) / 2, 0, 1)
  frames = np.repeat(background[None], num_steps, axis=0)
  side = max(1, min(height, width) // 5)
  start = rng.uniform(0, 1, 2)
  velocity = rng.uniform(-0.05, 0.05, 2)
  colour = rng.uniform(0, 255, 3).astype(np.float32)
  for t in range(num_steps):
    y, x = np.clip(start + t * velocity, 0, 1) * [height - side, width - side]
    frames[t, int(y):int(y) + side, int(x):int(x) + side] = colour
  frames += rng.normal(0.0, 3.0, frames.shape).astype(np.float32)
  return np.clip(frames, 0, 255).astype(np.uint8)


def synthetic_actions(rng: np.random.Generator, num_steps: int) -> dict[str, np.ndarray]:
  """Random actions [num_steps, dim] within the RT-1 action bounds; terminate at the last step."""
  actions = {}
  for key, spec in specs.rt1_action_spec().items():
    if spec.is_discrete:
      continue
    actions[key] = rng.uniform(spec.minimum, spec.maximum,
                               (num_steps, *spec.shape)).astype(np.float32)
  mode = np.ones(num_steps, np.int64)
  mode[-1] = 0
  actions["terminate_episode"] = np.eye(3, dtype=np.int32)[mode]
  return actions


def synthetic_episode(rng: np.random.Generator, num_steps: int,
                      image_shape: tuple[int, int, int] = fractal_schema.FRACTAL_IMAGE_SHAPE,
                      instruction: str = "pick coke can",
                      embedding: np.ndarray | None = None) -> dict[str, Any]:
  """One episode's ``steps`` dict, as :meth:`FractalRLDSWriter.add_episode` takes it."""
  if num_steps < 1:
    raise ValueError(f"num_steps: expected >= 1, got {num_steps}")
  if embedding is None:
    embedding = rng.normal(size=(fractal_schema.EMBEDDING_SIZE,)).astype(np.float32)
  return {
      "observation": {
          "image": synthetic_image_sequence(rng, num_steps, image_shape),
          "natural_language_embedding": np.broadcast_to(
              np.asarray(embedding, np.float32), (num_steps, fractal_schema.EMBEDDING_SIZE)),
          "natural_language_instruction": instruction,
          **rlds_writer.zero_robot_state(num_steps),
      },
      "action": synthetic_actions(rng, num_steps),
      "reward": (np.arange(num_steps) == num_steps - 1).astype(np.float32),
      "is_terminal": np.arange(num_steps) == num_steps - 1,
  }


def synthetic_episodes(*, num_episodes: int, steps_per_episode: int | tuple[int, int],
                       image_shape: tuple[int, int, int] = fractal_schema.FRACTAL_IMAGE_SHAPE,
                       instructions: Sequence[str] = ("pick coke can",),
                       seed: int = 0) -> Iterator[dict[str, Any]]:
  """Yields ``num_episodes`` synthetic steps dicts, deterministically from ``seed``.

  ``steps_per_episode`` is a length or an inclusive (min, max) range drawn per episode;
  episode ``i`` gets instruction ``instructions[i % len(instructions)]`` with one fixed random
  embedding per instruction.
  """
  rng = np.random.default_rng(seed)
  embeddings = {s: rng.normal(size=(fractal_schema.EMBEDDING_SIZE,)).astype(np.float32)
                for s in instructions}
  lo, hi = ((steps_per_episode, steps_per_episode) if isinstance(steps_per_episode, int)
            else steps_per_episode)
  for i in range(num_episodes):
    instruction = instructions[i % len(instructions)]
    yield synthetic_episode(rng, int(rng.integers(lo, hi + 1)), image_shape, instruction,
                            embeddings[instruction])


def write_synthetic_dataset(data_dir: str | os.PathLike, name: str, *, version: str = "1.0.0",
                            episodes_per_shard: int = 16, file_format: str = "tfrecord",
                            image_encoding: str = "jpeg", progress: bool = False,
                            **episode_kwargs: Any) -> str:
  """Writes :func:`synthetic_episodes` (``episode_kwargs``) with keys ``str(i)``.

  Returns the dataset folder (``<data_dir>/<name>/<version>``). Resumes an interrupted write;
  a finished one is returned without generating its episodes again.
  """
  image_shape = episode_kwargs.get("image_shape", fractal_schema.FRACTAL_IMAGE_SHAPE)
  with rlds_writer.FractalRLDSWriter(data_dir, name, version=version, image_shape=image_shape,
                                     episodes_per_shard=episodes_per_shard,
                                     file_format=file_format,
                                     image_encoding=image_encoding) as writer:
    count = episode_kwargs.get("num_episodes")  # synthetic_episodes refuses a missing one
    if count is not None and {str(i) for i in range(count)} <= writer.completed_keys:
      return writer.dataset_dir
    # An interrupted write regenerates every episode (one random stream) and skips the
    # written ones.
    episodes = synthetic_episodes(**episode_kwargs)
    for i, steps in enumerate(tqdm(episodes, total=episode_kwargs.get("num_episodes"),
                                   desc=f"writing {name}", disable=not progress)):
      if str(i) not in writer.completed_keys:
        writer.add_episode(steps, key=str(i))
    return writer.dataset_dir


def write_unvalidated_dataset(data_dir: str | os.PathLike, name: str,
                              episodes: Sequence[dict[str, Any]],
                              image_shape: tuple[int, int, int], version: str = "1.0.0") -> str:
  """Writes steps dicts in the fractal schema WITHOUT the writer's checks (for error tests).

  Lets tests produce what real data may contain and the writer refuses: NaN actions, empty
  episodes, broken one-hots. Returns the dataset folder.
  """
  storage.refuse_remote_write(data_dir, "data_dir")
  folder = os.path.join(os.fspath(data_dir), name, version)
  os.makedirs(folder, exist_ok=True)
  features = fractal_schema.fractal_features(image_shape)
  serialize = rlds_writer.EpisodeSerializer(features, "jpeg")
  metadata = rlds_writer.default_episode_metadata()
  records = []
  for steps in episodes:
    num_steps = len(steps["reward"])
    flags = {"is_first": np.arange(num_steps) == 0,
             "is_last": np.arange(num_steps) == num_steps - 1}
    observation = dict(steps["observation"])
    if isinstance(observation["natural_language_instruction"], str):
      observation["natural_language_instruction"] = [
          observation["natural_language_instruction"]] * num_steps
    records.append(serialize({"steps": {**flags, **steps, "observation": observation},
                              **metadata}))
  template = rlds_writer.shard_template(folder, name, "train", "tfrecord")
  rlds_writer.write_shard(os.fspath(template.sharded_filepath(shard_index=0, num_shards=None)),
                          records, "tfrecord")
  rlds_writer.write_dataset_info(folder, name, version, features, "tfrecord", "train",
                                 [len(records)], sum(len(r) for r in records))
  return folder
