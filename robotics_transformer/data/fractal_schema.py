"""The feature schema of the RT-1 dataset ``fractal20220817_data`` (TFDS/RLDS, version 0.1.0).

One TFDS example is one episode: episode metadata (``aspects``, ``attributes``) and a nested
``steps`` dataset whose elements hold ``observation``, ``action``, ``reward``, ``is_first``,
``is_last`` and ``is_terminal`` (no ``discount``). Shapes, dtypes and key names follow the
public dataset (see ``shared/reference/rlds_fractal.md``); the image shape is a parameter so
small test sets and small-image simulator demos use the same schema.

This module only describes the schema; :mod:`robotics_transformer.data.rlds_writer` writes it
and the input pipeline reads and validates against it. Only the feature builders import TFDS,
so the constants (read by the data config, the simulator and the adapters) come without it.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from robotics_transformer import specs

if TYPE_CHECKING:
  import tensorflow_datasets as tfds

FRACTAL_NAME = "fractal20220817_data"
FRACTAL_VERSION = "0.1.0"
FRACTAL_IMAGE_SHAPE: tuple[int, int, int] = (256, 320, 3)

# Float32 robot-state observations of fractal (the network reads none of them).
ROBOT_STATE_SHAPES: Mapping[str, tuple[int, ...]] = {
    "base_pose_tool_reached": (7,),  # position (3) + quaternion (4)
    "gripper_closed": (1,),
    "gripper_closedness_commanded": (1,),
    "height_to_bottom": (1,),
    "orientation_box": (2, 3),
    "orientation_start": (4,),
    "robot_orientation_positions_box": (3, 3),
    "rotation_delta_to_go": (3,),
    "src_rotation": (4,),
    "vector_to_go": (3,),
    "workspace_bounds": (3, 3),
}

EMBEDDING_SIZE = specs.EMBEDDING_SIZE

# Action keys with their shapes and dtypes: exactly the released RT-1 action spec.
ACTION_SHAPES: Mapping[str, tuple[int, ...]] = {
    k: s.shape for k, s in sorted(specs.rt1_action_spec().items())}
ACTION_DTYPES: Mapping[str, np.dtype] = {
    k: s.dtype for k, s in sorted(specs.rt1_action_spec().items())}

# Episode metadata: boolean ``aspects`` and int64 ``attributes`` each with a ``*_name`` string.
ASPECT_KEYS: tuple[str, ...] = (
    "already_success", "feasible", "has_aspects", "success", "undesirable")
ATTRIBUTE_KEYS: tuple[str, ...] = (
    "collection_mode", "data_type", "env", "location", "objects_family", "task_family")

STEP_FLAG_KEYS: tuple[str, ...] = ("is_first", "is_last", "is_terminal")

IMAGE_ENCODINGS: tuple[str, ...] = ("jpeg", "png")


def _tfds():
  """The ``tensorflow_datasets`` module, imported when a feature is first built."""
  return importlib.import_module("tensorflow_datasets")


def check_image_shape(image_shape: tuple[int, ...]) -> tuple[int, int, int]:
  """Returns ``image_shape`` as a tuple (H, W, 3); raises ValueError when it is not one."""
  shape = tuple(int(d) for d in image_shape)
  if len(shape) != 3 or shape[2] != 3 or shape[0] < 1 or shape[1] < 1:
    raise ValueError(f"image_shape: expected (height, width, 3), got {tuple(image_shape)}")
  return shape  # type: ignore[return-value]


def observation_features(image_shape: tuple[int, int, int] = FRACTAL_IMAGE_SHAPE,
                         image_encoding: str = "jpeg") -> tfds.features.FeaturesDict:
  """The per-step ``observation`` features of fractal."""
  tfds = _tfds()
  image_shape = check_image_shape(image_shape)
  if image_encoding not in IMAGE_ENCODINGS:
    raise ValueError(
        f"image_encoding: expected one of {IMAGE_ENCODINGS}, got {image_encoding!r}")
  features = {
      "image": tfds.features.Image(
          shape=image_shape, dtype=np.uint8, encoding_format=image_encoding,
          doc="Head camera RGB image."),
      "natural_language_embedding": tfds.features.Tensor(
          shape=(EMBEDDING_SIZE,), dtype=np.float32,
          doc="Sentence embedding of the instruction."),
      "natural_language_instruction": tfds.features.Text(doc="The instruction."),
  }
  for key, shape in ROBOT_STATE_SHAPES.items():
    features[key] = tfds.features.Tensor(shape=shape, dtype=np.float32)
  return tfds.features.FeaturesDict(features)


def action_features() -> tfds.features.FeaturesDict:
  """The per-step ``action`` features (the released RT-1 action spec)."""
  tfds = _tfds()
  return tfds.features.FeaturesDict({
      key: tfds.features.Tensor(shape=ACTION_SHAPES[key], dtype=ACTION_DTYPES[key])
      for key in ACTION_SHAPES})


def episode_metadata_features() -> dict[str, tfds.features.FeaturesDict]:
  """The episode-level ``aspects`` and ``attributes`` features."""
  tfds = _tfds()
  attributes: dict[str, tfds.features.FeatureConnector] = {}
  for key in ATTRIBUTE_KEYS:
    attributes[key] = tfds.features.Scalar(dtype=np.int64)
    attributes[f"{key}_name"] = tfds.features.Text()
  return {
      "aspects": tfds.features.FeaturesDict(
          {key: tfds.features.Scalar(dtype=np.bool_) for key in ASPECT_KEYS}),
      "attributes": tfds.features.FeaturesDict(attributes),
  }


def fractal_features(image_shape: tuple[int, int, int] = FRACTAL_IMAGE_SHAPE,
                     image_encoding: str = "jpeg") -> tfds.features.FeaturesDict:
  """The full episode feature of ``fractal20220817_data`` with a given image shape.

  Args:
    image_shape: (height, width, 3) of ``observation/image``; fractal uses (256, 320, 3).
    image_encoding: how images are stored in the files, "jpeg" (as fractal) or "png".

  Returns:
    ``FeaturesDict({"steps": Dataset({...}), "aspects": ..., "attributes": ...})``.
  """
  tfds = _tfds()
  step = {
      "observation": observation_features(image_shape, image_encoding),
      "action": action_features(),
      "reward": tfds.features.Scalar(dtype=np.float32),
      **{key: tfds.features.Scalar(dtype=np.bool_) for key in STEP_FLAG_KEYS},
  }
  return tfds.features.FeaturesDict({
      "steps": tfds.features.Dataset(step),
      **episode_metadata_features(),
  })
