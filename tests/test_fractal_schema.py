"""The fractal feature schema against the table in shared/reference/rlds_fractal.md."""

import numpy as np
import pytest
import tensorflow_datasets as tfds

from robotics_transformer.data import fractal_schema

# Transcribed by hand from rlds_fractal.md ("Feature spec").
DOC_ROBOT_STATE = {
    "base_pose_tool_reached": (7,), "gripper_closed": (1,),
    "gripper_closedness_commanded": (1,), "height_to_bottom": (1,), "orientation_box": (2, 3),
    "orientation_start": (4,), "robot_orientation_positions_box": (3, 3),
    "rotation_delta_to_go": (3,), "src_rotation": (4,), "vector_to_go": (3,),
    "workspace_bounds": (3, 3),
}
DOC_ACTIONS = {
    "world_vector": ((3,), np.float32), "rotation_delta": ((3,), np.float32),
    "gripper_closedness_action": ((1,), np.float32),
    "base_displacement_vector": ((2,), np.float32),
    "base_displacement_vertical_rotation": ((1,), np.float32),
    "terminate_episode": ((3,), np.int32),
}


def test_step_features_match_reference_doc():
  features = fractal_schema.fractal_features()
  step = features["steps"].feature
  assert set(step.keys()) == {"observation", "action", "reward", "is_first", "is_last",
                              "is_terminal"}  # no "discount"
  obs = step["observation"]
  assert set(obs.keys()) == {"image", "natural_language_embedding",
                             "natural_language_instruction", *DOC_ROBOT_STATE}
  assert obs["image"].shape == (256, 320, 3) and obs["image"].np_dtype == np.uint8
  assert obs["natural_language_embedding"].shape == (512,)
  for key, shape in DOC_ROBOT_STATE.items():
    assert obs[key].shape == shape and obs[key].np_dtype == np.float32, key
  for key, (shape, dtype) in DOC_ACTIONS.items():
    assert step["action"][key].shape == shape and step["action"][key].np_dtype == dtype, key
  assert set(step["action"].keys()) == set(DOC_ACTIONS)
  assert step["reward"].shape == () and step["reward"].np_dtype == np.float32
  for flag in ("is_first", "is_last", "is_terminal"):
    assert step[flag].np_dtype == np.bool_


def test_episode_metadata_matches_reference_doc():
  features = fractal_schema.fractal_features()
  assert set(features["aspects"].keys()) == {
      "already_success", "feasible", "has_aspects", "success", "undesirable"}
  attributes = features["attributes"]
  for key in ("collection_mode", "data_type", "env", "location", "objects_family",
              "task_family"):
    assert attributes[key].np_dtype == np.int64
    assert isinstance(attributes[f"{key}_name"], tfds.features.Text)


def test_image_shape_is_a_parameter():
  step = fractal_schema.fractal_features((32, 40, 3), "png")["steps"].feature
  assert step["observation"]["image"].shape == (32, 40, 3)
  assert step["observation"]["image"].encoding_format == "png"


@pytest.mark.parametrize("bad", [(32, 40), (32, 40, 4), (0, 40, 3)])
def test_bad_image_shape_is_rejected(bad):
  with pytest.raises(ValueError, match="image_shape"):
    fractal_schema.fractal_features(bad)


def test_bad_encoding_is_rejected():
  with pytest.raises(ValueError, match="image_encoding"):
    fractal_schema.fractal_features((8, 8, 3), "gif")
