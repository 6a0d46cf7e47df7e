"""Keras EfficientNet layer order and weight layout changes, against Keras itself."""

import numpy as np
import pytest

from robotics_transformer.film_efficientnet import keras_layout
from robotics_transformer.film_efficientnet.film_efficientnet_encoder import IMAGENET_STDDEV_RGB
from robotics_transformer.film_efficientnet.keras_layout import Layout, Target

keras = pytest.importorskip(
    "keras", reason="the reference layer order is Keras's (the 'tf' extra installs Keras)")


def test_layer_order_is_keras_weighted_layer_order():
  model = keras.applications.EfficientNetB0(include_top=False, weights=None, input_shape=None)
  keras_names = [l.name for l in model.layers if l.weights]
  ours = keras_layout.keras_layers(1.0, 1.0, include_film=False)
  assert keras_names[0].startswith("normalization") and ours[0].kind == "normalization"
  assert [l.keras_name for l in ours[1:]] == keras_names[1:]
  by_name = {l.name: l for l in model.layers}
  for layer in ours[1:]:
    weights = {w.name for w in by_name[layer.keras_name].weights}
    expected = {"depthwise_kernel": "kernel"}  # Keras 3's name of the depthwise kernel.
    assert {expected.get(k, k) for k in layer.weights(fold_rescaling=False)} == weights


def test_film_layers_follow_each_block():
  layers = keras_layout.keras_layers(1.2, 1.4, include_film=True)
  assert len(layers) == 235  # rt1main: layer_with_weights-0 ... -234.
  films = [i for i, l in enumerate(layers) if l.kind == "film"]
  assert len(films) == 26 and all(layers[i - 1].keras_name.endswith("_project_bn") for i in films)
  assert layers[9] == keras_layout.KerasLayer("block1a_film", "film", ("block1a_film",))


def test_layouts():
  k = np.arange(3 * 3 * 4, dtype=np.float32).reshape(3, 3, 4, 1)
  flax = Layout.DEPTHWISE.apply(k)
  assert flax.shape == (3, 3, 1, 4) and flax[2, 1, 0, 3] == k[2, 1, 3, 0]
  with pytest.raises(ValueError, match=r"\(k, k, C, 1\)"):
    Layout.DEPTHWISE.shape((3, 3, 4, 2))
  np.testing.assert_allclose(Layout.STEM_VARIANCE.apply(np.ones(3, np.float32)),
                             IMAGENET_STDDEV_RGB, rtol=1e-7)
  norm = keras_layout.keras_layers(1.0, 1.0, include_film=False)[0]
  assert norm.weights(fold_rescaling=False)["variance"].layout is Layout.COPY
  assert norm.weights(fold_rescaling=True)["variance"].layout is Layout.STEM_VARIANCE
  assert norm.weights(fold_rescaling=True)["count"] is None


def test_set_leaf_and_flat_leaves():
  tree = {}
  keras_layout.set_leaf(tree, Target("params", ("a", "b")), np.zeros((2, 3)))
  assert keras_layout.flat_leaves(tree) == {"params/a/b": (2, 3)}
  with pytest.raises(ValueError, match="written twice"):
    keras_layout.set_leaf(tree, Target("params", ("a", "b")), np.zeros((2, 3)))
