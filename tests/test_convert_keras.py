"""Keras EfficientNet .h5 -> Flax EfficientNet: feature maps equal Keras' own on smooth images.

Three files, one per way the stem normalisation can be stored:
* B0 built with ``weights=None`` and saved with ``model.save`` (full-model h5, Keras 3 names):
  no extra rescaling, variance copied.
* B0 built with ``weights="imagenet"`` (Keras' download replaced by the first file), so Keras
  adds ``Rescaling(1/sqrt(std))``, then saved: folded (found in the layer list).
* B3 in the shipped weights-only layout with Keras 2 names and no rescaling layer listed,
  variance = ImageNet std (as ``efficientnetb3_notop.h5``), compared with the Keras model that
  ``weights="imagenet"`` builds from it: folded (found from the std).
BatchNorm statistics and the Normalization state are randomised so that every one matters.
"""

import subprocess
import sys

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hide_tensorflow import env_without_tensorflow

from robotics_transformer.film_efficientnet import convert_keras
from robotics_transformer.film_efficientnet.film_efficientnet_encoder import (
    IMAGENET_MEAN_RGB, IMAGENET_STDDEV_RGB, VARIANTS, EfficientNet, block_layout)
from robotics_transformer.film_efficientnet.pretrained_efficientnet_encoder import (
    EfficientNetEncoder, load_pretrained_efficientnet)

keras = pytest.importorskip(
    "keras", reason="the reference EfficientNets are Keras's (the 'tf' extra installs Keras)")

TOLERANCE = 1e-3  # max |flax - keras| / max |keras|, at every compared layer


def smooth_images(seed: int, n: int, size: int) -> np.ndarray:
  """Photo-like images in [0, 255]: bicubic-upsampled random colour fields plus a gradient."""
  rng = np.random.default_rng(seed)
  coarse = rng.uniform(0, 255, (n, 6, 6, 3)).astype(np.float32)
  img = np.asarray(jax.image.resize(coarse, (n, size, size, 3), "cubic"))
  ramp = np.linspace(-30, 30, size, dtype=np.float32)
  return np.clip(img + ramp[None, :, None, None], 0, 255).astype(np.float32)


def randomize_statistics(model, seed: int, mean, variance) -> None:
  rng = np.random.default_rng(seed)
  for layer in model.layers:
    if isinstance(layer, keras.layers.BatchNormalization):
      c = layer.weights[0].shape[0]
      layer.set_weights([rng.uniform(0.7, 1.3, c), rng.normal(0, 0.1, c),
                         rng.normal(0, 0.2, c), rng.uniform(0.5, 2.0, c)])
    elif isinstance(layer, keras.layers.Normalization):
      layer.set_weights([np.asarray(mean), np.asarray(variance), np.asarray(0)])
      layer.finalize_state()


def write_shipped_style(model, path) -> None:
  """The layout of Keras' downloadable weights files: root ``layer_names``, one group per layer,
  Keras 2 weight names (``layer/weight:0``), trainable weights first."""
  with h5py.File(path, "w") as f:
    f.attrs["layer_names"] = np.array([l.name.encode() for l in model.layers])
    f.attrs["backend"], f.attrs["keras_version"] = b"tensorflow", b"2.4.0"
    for layer in model.layers:
      group = f.create_group(layer.name)
      weights = layer.trainable_weights + layer.non_trainable_weights
      names = [f"{layer.name}/{w.name}:0" for w in weights]
      group.attrs["weight_names"] = np.array([n.encode() for n in names])
      for name, w in zip(names, weights):
        group.create_dataset(name, data=np.asarray(w))


def imagenet_model(builder, weights_file, monkeypatch):
  """``builder(weights="imagenet")`` with Keras' download replaced by ``weights_file``."""
  monkeypatch.setattr("keras.src.utils.file_utils.get_file", lambda *a, **k: str(weights_file))
  return builder(include_top=False, weights="imagenet", input_shape=None)


def feature_errors(variant: str, variables, model, images) -> dict[str, float]:
  """max |flax - keras| / max |keras| at the stem BN, every block's output and the top.

  Every block is compared: a randomly initialised EfficientNet contracts, so its top features
  alone depend little on the input (and on the stem normalisation).
  """
  v = VARIANTS[variant]
  blocks = block_layout(v.width_coefficient, v.depth_coefficient)
  keras_names = ["stem_bn"] + [f"{b.name}_{'add' if b.has_residual else 'project_bn'}"
                               for b in blocks] + ["top_activation"]
  probe = keras.Model(model.input, [model.get_layer(n).output for n in keras_names])
  refs = [np.asarray(r) for r in probe(images, training=False)]
  net = EfficientNet(v.width_coefficient, v.depth_coefficient, include_film=False)
  top, state = jax.jit(lambda v, x: net.apply(v, x, capture_intermediates=True,
                                              mutable=["intermediates"]))(variables, images)
  inter = state["intermediates"]
  ours = [inter["stem_bn"]["__call__"][0]] + [inter[b.name]["__call__"][0] for b in blocks]
  ours.append(top)
  errors = {}
  for name, a, ref in zip(keras_names, ours, refs):
    assert a.shape == ref.shape, name
    errors[name] = float(np.max(np.abs(np.asarray(a) - ref)) / np.max(np.abs(ref)))
  return errors


@pytest.fixture(scope="module")
def b0_plain(tmp_path_factory):
  """A weights=None B0 with random statistics, saved as a full-model legacy .h5."""
  model = keras.applications.EfficientNetB0(include_top=False, weights=None, input_shape=None)
  randomize_statistics(model, 0, mean=(0.3, 0.5, 0.6), variance=(0.04, 0.09, 0.0625))
  path = tmp_path_factory.mktemp("b0") / "b0_plain.h5"
  model.save(str(path))
  return model, path


def test_b0_without_rescaling_via_cli(b0_plain, tmp_path):
  model, path = b0_plain
  out = tmp_path / "converted"
  # The converter runs with TensorFlow hidden: it reads the .h5 with h5py only (issue 19).
  result = subprocess.run([sys.executable, "-m", "robotics_transformer.film_efficientnet."
                           "convert_keras", "--h5", str(path), "--out", str(out)],
                          capture_output=True, text=True, check=False,
                          env=env_without_tensorflow(tmp_path))
  assert result.returncode == 0, result.stderr[-3000:]
  assert "B0 (stem rescaling folded: False)" in result.stdout
  variables = convert_keras.load_converted(str(out))
  np.testing.assert_allclose(variables["batch_stats"]["normalization_variance"],
                             [0.04, 0.09, 0.0625], rtol=1e-6)
  error = max(feature_errors("b0", variables, model, smooth_images(1, 2, 96)).values())
  print(f"B0 (no rescaling) max relative feature error: {error:.2e}")
  assert error < TOLERANCE

  # The encoder's loader puts it into the "net" sub-tree and leaves the FiLM layers alone.
  encoder = EfficientNetEncoder(model_variant="b0", resolution=64)
  shapes = jax.eval_shape(lambda: encoder.init(
      jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3)), jnp.zeros((1, 512))))
  ones = jax.tree_util.tree_map(lambda s: np.ones(s.shape, s.dtype), shapes)
  loaded = load_pretrained_efficientnet(ones, str(out), path=("net",))
  np.testing.assert_array_equal(loaded["params"]["net"]["block3a"]["dwconv"]["kernel"],
                                variables["params"]["block3a"]["dwconv"]["kernel"])
  assert np.all(np.asarray(loaded["params"]["net"]["block3a_film"]["projection_add"]["kernel"])
                == 1)


def test_b0_with_rescaling_layer(b0_plain, tmp_path, monkeypatch):
  _, plain_path = b0_plain
  model = imagenet_model(keras.applications.EfficientNetB0, plain_path, monkeypatch)
  names = [l.name for l in model.layers]
  assert names[names.index(next(n for n in names if n.startswith("normalization"))) + 1
               ].startswith("rescaling")
  path = tmp_path / "b0_rescaled.h5"
  model.save(str(path))
  variant, variables, folded = convert_keras.convert_h5(str(path))
  assert variant == "b0" and folded
  np.testing.assert_allclose(variables["batch_stats"]["normalization_variance"],
                             np.multiply([0.04, 0.09, 0.0625], IMAGENET_STDDEV_RGB), rtol=1e-6)
  error = max(feature_errors("b0", variables, model, smooth_images(2, 2, 96)).values())
  print(f"B0 (rescaling layer) max relative feature error: {error:.2e}")
  assert error < TOLERANCE
  _, unfolded, folded = convert_keras.convert_h5(str(path), stem_rescaling="copy")
  assert not folded
  np.testing.assert_allclose(unfolded["batch_stats"]["normalization_variance"],
                             [0.04, 0.09, 0.0625], rtol=1e-6)


def test_b3_shipped_layout(tmp_path, monkeypatch):
  plain = keras.applications.EfficientNetB3(include_top=False, weights=None, input_shape=None)
  randomize_statistics(plain, 3, mean=IMAGENET_MEAN_RGB, variance=IMAGENET_STDDEV_RGB)
  path = tmp_path / "efficientnetb3_notop.h5"
  write_shipped_style(plain, path)
  names = convert_keras.read_h5(str(path))[0]
  normalization = next(n for n in names if n.startswith("normalization"))
  assert names[names.index(normalization) + 1] == "stem_conv_pad"  # No rescaling listed.
  model = imagenet_model(keras.applications.EfficientNetB3, path, monkeypatch)
  variant, variables, folded = convert_keras.convert_h5(str(path))
  assert variant == "b3" and folded
  error = max(feature_errors("b3", variables, model, smooth_images(4, 1, 128)).values())
  print(f"B3 (shipped layout) max relative feature error: {error:.2e}")
  assert error < TOLERANCE


def test_errors(b0_plain, tmp_path):
  model, path = b0_plain
  new_format = tmp_path / "model.weights.h5"
  model.save_weights(str(new_format))
  with pytest.raises(ValueError, match="not a legacy Keras HDF5"):
    convert_keras.convert_h5(str(new_format))
  with pytest.raises(ValueError, match="stem_rescaling must be one of"):
    convert_keras.convert_h5(str(path), stem_rescaling="maybe")
  with pytest.raises(FileNotFoundError, match="not a converted EfficientNet"):
    convert_keras.load_converted(str(tmp_path))
  layers = dict(convert_keras.read_h5(str(path))[1])
  del layers["block7a_dwconv"]
  with pytest.raises(ValueError, match="match no EfficientNet"):
    convert_keras.detect_variant("x.h5", layers)


def test_cli_help():
  result = subprocess.run([sys.executable, "-m", "robotics_transformer.film_efficientnet."
                           "convert_keras", "--help"], capture_output=True, text=True,
                          check=False)
  assert "--h5" in result.stdout and "--stem_rescaling" in result.stdout
