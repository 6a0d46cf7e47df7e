"""Specs against the released policy spec (values read off rt1main_policy_specs.pbtxt)."""

import numpy as np
import pytest

from robotics_transformer import specs

# (key, shape, dtype, minimum, maximum) as listed in the pbtxt's action spec.
RELEASED_ACTIONS = [
    ("base_displacement_vector", (2,), np.float32, -1.0, 1.0),
    ("base_displacement_vertical_rotation", (1,), np.float32, -3.1415927, 3.1415927),
    ("gripper_closedness_action", (1,), np.float32, -1.0, 1.0),
    ("rotation_delta", (3,), np.float32, -1.5707964, 1.5707964),
    ("terminate_episode", (3,), np.int32, 0, 1),
    ("world_vector", (3,), np.float32, -1.0, 1.0),
]


@pytest.mark.parametrize("key,shape,dtype,lo,hi", RELEASED_ACTIONS)
def test_released_action_spec(key, shape, dtype, lo, hi):
  spec = specs.rt1_action_spec()[key]
  assert spec.shape == shape and spec.dtype == dtype
  np.testing.assert_array_equal(spec.minimum, np.full(shape, lo, dtype))
  np.testing.assert_array_equal(spec.maximum, np.full(shape, hi, dtype))


def test_action_order_and_token_count():
  assert set(specs.RT1_ACTION_ORDER) == set(specs.rt1_action_spec())
  assert specs.RT1_ACTION_ORDER[0] == "terminate_episode"
  assert specs.num_action_tokens(specs.rt1_action_spec()) == 11


def test_observation_spec():
  obs = specs.rt1_observation_spec()
  assert obs["image"].shape == (256, 320, 3) and obs["image"].dtype == np.uint8
  assert obs["natural_language_embedding"].shape == (512,)


def test_bounded_spec_errors():
  with pytest.raises(ValueError, match="minimum"):
    specs.BoundedArraySpec((2,), np.float32, "x", 1.0, -1.0)
  spec = specs.ArraySpec((3,), np.float32, "v")
  with pytest.raises(ValueError, match=r"expected trailing shape \(3,\), got shape \(4,\)"):
    spec.check(np.zeros(4, np.float32))
  with pytest.raises(ValueError, match="expected dtype"):
    spec.check(np.zeros(3, np.int32))
  spec.check(np.zeros((5, 3), np.float32))


def test_embedding_size_is_the_released_observation_width():
  # The released policy spec's natural_language_embedding is float32 (512,), the Universal
  # Sentence Encoder's output; the dataset schema and the observation spec use the constant.
  from robotics_transformer.data import fractal_schema
  assert specs.EMBEDDING_SIZE == 512
  assert fractal_schema.EMBEDDING_SIZE == 512
  assert specs.rt1_observation_spec(8, 10)["natural_language_embedding"].shape == (512,)


def _observation(lead, h=4, w=5, d=512, image_dtype=np.uint8):
  return {"image": np.zeros(lead + (h, w, 3), image_dtype),
          "natural_language_embedding": np.zeros(lead + (d,), np.float32)}


def test_check_observation_accepts_the_spec_and_returns_leading_dims():
  spec = specs.rt1_observation_spec(4, 5)
  assert specs.check_observation(_observation((2,)), spec, 1) == (2,)
  assert specs.check_observation(_observation((2, 6)), spec, 2) == (2, 6)
  extra = dict(_observation((3,)), other=np.zeros(7))  # keys the spec does not name are fine
  assert specs.check_observation(extra, spec, 1) == (3,)
  # None dims: any size (the network's spec: any image size and embedding width).
  anything = specs.rt1_observation_spec(None, None, None)
  assert specs.check_observation(_observation((1,), h=9, w=2, d=7, image_dtype=np.float32),
                                 anything, 1, check_dtypes=False) == (1,)


@pytest.mark.parametrize("observation,leading_ndim,error,message", [
    ({"image": np.zeros((2, 4, 5, 3), np.uint8)}, 1, KeyError,
     r"obs is missing 'natural_language_embedding'; got keys \['image'\]"),
    (_observation((2,), h=6), 1, ValueError,
     r"obs\['image'\]: expected \[B, 4, 5, 3\], got \(2, 6, 5, 3\)"),
    (_observation((2, 6)), 1, ValueError,
     r"obs\['image'\]: expected \[B, 4, 5, 3\], got \(2, 6, 4, 5, 3\)"),
    (dict(_observation((2,)), natural_language_embedding=np.zeros((3, 512), np.float32)), 1,
     ValueError, r"obs\['natural_language_embedding'\]: expected \[2, 512\], got \(3, 512\)"),
    (_observation((2,), d=7), 1, ValueError,
     r"obs\['natural_language_embedding'\]: expected \[2, 512\], got \(2, 7\)"),
    (_observation((2,), image_dtype=np.float32), 1, ValueError,
     r"obs\['image'\]: expected uint8, got float32"),
])
def test_check_observation_names_key_expected_and_found(observation, leading_ndim, error,
                                                        message):
  with pytest.raises(error, match=message):
    specs.check_observation(observation, specs.rt1_observation_spec(4, 5), leading_ndim,
                            where="obs")


def _batch(b=2, t=3):
  action_spec = specs.rt1_action_spec()
  return {"observation": _observation((b, t)),
          "action": {k: np.zeros((b, t) + s.shape, s.dtype) for k, s in action_spec.items()},
          "pad_mask": np.ones((b, t), bool), "loss_mask": np.ones((b,), np.float32)}


def test_check_batch():
  obs_spec, action_spec = specs.rt1_observation_spec(4, 5), specs.rt1_action_spec()
  assert specs.check_batch(_batch(), obs_spec, action_spec) == (2, 3)
  bad = _batch()
  del bad["loss_mask"]
  with pytest.raises(KeyError, match=r"batch is missing 'loss_mask'"):
    specs.check_batch(bad, obs_spec, action_spec)
  bad = _batch()
  bad["action"]["world_vector"] = np.zeros((2, 4, 3), np.float32)
  with pytest.raises(ValueError, match=r"batch\['action'\]\['world_vector'\]: expected "
                                       r"\[2, 3, 3\], got \(2, 4, 3\)"):
    specs.check_batch(bad, obs_spec, action_spec)
  bad = _batch()
  bad["action"]["terminate_episode"] = np.zeros((2, 3, 3), np.float32)
  with pytest.raises(ValueError, match=r"\['terminate_episode'\]: expected int32, got float32"):
    specs.check_batch(bad, obs_spec, action_spec)
  bad = _batch()
  bad["pad_mask"] = np.ones((2, 2), bool)
  with pytest.raises(ValueError, match=r"batch\['pad_mask'\]: expected \[2, 3\], got \(2, 2\)"):
    specs.check_batch(bad, obs_spec, action_spec)
  bad = _batch()
  bad["loss_mask"] = np.ones((3,), np.float32)
  with pytest.raises(ValueError, match=r"batch\['loss_mask'\]: expected \[2\], got \(3,\)"):
    specs.check_batch(bad, obs_spec, action_spec)


def test_zero_and_random_values_follow_the_spec():
  spec = specs.rt1_observation_spec(4, 5)
  zeros = specs.zero_values(spec, (2, 3))
  assert zeros["image"].shape == (2, 3, 4, 5, 3) and zeros["image"].dtype == np.uint8
  assert zeros["natural_language_embedding"].shape == (2, 3, 512)
  assert not zeros["image"].any() and not zeros["natural_language_embedding"].any()
  got = specs.random_values(spec, (2,), np.random.default_rng(7))
  # The draws written out: the image's uniform bytes first, then the normal embedding.
  rng = np.random.default_rng(7)
  np.testing.assert_array_equal(got["image"], rng.integers(0, 256, (2, 4, 5, 3), np.uint8))
  np.testing.assert_array_equal(got["natural_language_embedding"],
                                rng.normal(size=(2, 512)).astype(np.float32))
  assert got["natural_language_embedding"].dtype == np.float32
  with pytest.raises(ValueError, match="'terminate_episode' has dtype int32"):
    specs.random_values(specs.rt1_action_spec(), (1,), rng)
