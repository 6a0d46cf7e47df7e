"""Keras ImageNet EfficientNet ``.h5`` -> this project's ``EfficientNet`` variables.

  python -m robotics_transformer.film_efficientnet.convert_keras --h5 PATH --out DIR

Reads the legacy Keras HDF5 formats: weights-only files (the ``efficientnetb3_notop.h5`` etc.
that ``keras.applications`` and the original RT-1 code download; layer groups at the root) and
full-model files (``model.save("x.h5")``; layer groups under ``model_weights``). Layers are found
by their Keras names (``stem_conv``, ``block1a_dwconv``, ...; the Normalization layer by its
``mean``/``variance``/``count`` weights, whatever its numbered name); the classification head
(``predictions``) of an ``include_top`` file is skipped. The variant (b0 ... b7) is detected
from the blocks present and the stem width. FiLM layers are absent from ImageNet models and stay
as the model initialises them (the identity). Layout changes: see ``keras_layout``.

Stem normalisation (``--stem_rescaling``; the Flax module holds the effective variance): Keras
applies ``Rescaling(1/sqrt(std))`` after the Normalization exactly when it builds the model with
``weights="imagenet"``, and its ImageNet files store the std as "variance". ``auto`` folds that
rescaling in (``variance * std``) when the file's layer list has a ``rescaling*`` layer right
after the Normalization (a model built with the rescaling and then saved), or when the stored
variance equals the ImageNet std (the shipped ImageNet files, saved before Keras added the
rescaling layer, which it applies whenever it loads them); otherwise (e.g. a ``weights=None``
model) the variance is copied as is. ``fold`` / ``copy`` force either.

Output: ``DIR/variables/`` (Orbax checkpoint of ``{"params", "batch_stats"}`` of an
``EfficientNet(include_film=False)``) and ``DIR/efficientnet.json`` (variant, source, whether the
rescaling was folded), read by ``load_converted`` and ``EfficientNetEncoder(weights=DIR)``.
Original counterpart: ``keras.applications.efficientnet`` weights loaded by RT-1's
``film_efficientnet_encoder.EfficientNet(weights="imagenet")``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from absl import flags

from robotics_transformer import cli
from robotics_transformer.film_efficientnet import keras_layout
from robotics_transformer.film_efficientnet.film_efficientnet_encoder import (
    IMAGENET_STDDEV_RGB, VARIANTS, EfficientNet, round_filters)

STEM_RESCALING_MODES = ("auto", "fold", "copy")
_SKIPPED_LAYERS = ("predictions",)
_NORMALIZATION_WEIGHTS = {"mean", "variance", "count"}
# Keras 3 names the depthwise kernel "kernel" (Keras 2 and the TF checkpoints: "depthwise_kernel").
_KERAS3_NAMES = {"depthwise": {"kernel": "depthwise_kernel"}}
METADATA_FILE = "efficientnet.json"
VARIABLES_DIR = "variables"


def _attr_list(group: h5py.Group, name: str) -> list[str]:
  """A list attribute, possibly split into ``name0``, ``name1``, ... (long layer lists)."""
  if name in group.attrs:
    chunks = [group.attrs[name]]
  else:
    chunks, i = [], 0
    while f"{name}{i}" in group.attrs:
      chunks.append(group.attrs[f"{name}{i}"])
      i += 1
  return [v.decode("utf8") if isinstance(v, bytes) else str(v) for c in chunks for v in c]


def read_h5(path: str) -> tuple[list[str], dict[str, dict[str, np.ndarray]]]:
  """(all layer names in model order, weighted layer -> short weight name -> value).

  Short weight names drop the layer prefix and Keras 2's ``:0`` (``stem_conv/kernel:0`` ->
  ``kernel``).
  """
  with h5py.File(path, "r") as f:
    root = f["model_weights"] if "model_weights" in f else f
    names = _attr_list(root, "layer_names")
    if not names:
      raise ValueError(f"{path}: no 'layer_names' attribute: not a legacy Keras HDF5 weights "
                       "file (Keras 3 '.weights.h5' files are not supported; save with "
                       "model.save('x.h5') or use the file keras.applications downloads)")
    layers = {}
    for name in names:
      weights = {}
      for weight in _attr_list(root[name], "weight_names"):
        short = weight.split("/")[-1].split(":")[0]
        weights[short] = np.asarray(root[name][weight])
      if weights:
        layers[name] = weights
  return names, layers


def _normalization_layer(path: str, layers: Mapping[str, Mapping]) -> str:
  found = [n for n, w in layers.items() if set(w) == _NORMALIZATION_WEIGHTS]
  if len(found) != 1:
    raise ValueError(f"{path}: expected one Normalization layer (weights mean, variance, "
                     f"count), found {found}")
  return found[0]


def detect_variant(path: str, layers: Mapping[str, Mapping]) -> str:
  """The EfficientNet variant whose layer names and stem width the file has."""
  names = {n for n in layers if n not in _SKIPPED_LAYERS}
  names.discard(_normalization_layer(path, layers))
  stem = layers.get("stem_conv", {}).get("kernel")
  for variant in ("b0", "b1", "b2", "b3", "b4", "b5", "b6", "b7"):
    v = VARIANTS[variant]
    expected = {l.keras_name for l in keras_layout.keras_layers(
        v.width_coefficient, v.depth_coefficient, include_film=False)
                if l.kind != "normalization"}
    if names == expected and stem is not None and (
        stem.shape[-1] == round_filters(32, v.width_coefficient)):
      return variant
  stem_shape = None if stem is None else stem.shape
  raise ValueError(f"{path}: layers match no EfficientNet b0-b7 ({len(names)} weighted layers, "
                   f"stem_conv kernel {stem_shape})")


def should_fold_rescaling(layer_names: list[str], normalization: str,
                          variance: np.ndarray) -> bool:
  """The ``auto`` rule of the module docstring."""
  i = layer_names.index(normalization)
  if i + 1 < len(layer_names) and layer_names[i + 1].startswith("rescaling"):
    return True
  return bool(np.allclose(variance, IMAGENET_STDDEV_RGB, rtol=0, atol=1e-6))


def convert_h5(path: str, stem_rescaling: str = "auto"
               ) -> tuple[str, dict, bool]:
  """(variant, {"params", "batch_stats"}, rescaling folded) of a Keras EfficientNet ``.h5``."""
  if stem_rescaling not in STEM_RESCALING_MODES:
    raise ValueError(f"stem_rescaling must be one of {STEM_RESCALING_MODES}, got "
                     f"{stem_rescaling!r}")
  layer_names, layers = read_h5(path)
  variant = detect_variant(path, layers)
  normalization = _normalization_layer(path, layers)
  fold = stem_rescaling == "fold" or (stem_rescaling == "auto" and should_fold_rescaling(
      layer_names, normalization, layers[normalization]["variance"]))
  v = VARIANTS[variant]
  mapping, kinds = {}, {}
  for layer in keras_layout.keras_layers(v.width_coefficient, v.depth_coefficient,
                                         include_film=False):
    stored = normalization if layer.kind == "normalization" else layer.keras_name
    kinds[stored] = layer.kind
    for weight, target in layer.weights(fold_rescaling=fold).items():
      mapping[f"{stored}/{weight}"] = target
  values = {}
  for name, weights in layers.items():
    if name not in _SKIPPED_LAYERS:
      aliases = _KERAS3_NAMES.get(kinds.get(name), {})
      values.update({f"{name}/{aliases.get(w, w)}": value for w, value in weights.items()})
  expected = keras_layout.flat_leaves(efficientnet_shapes(variant))
  keras_layout.check_mapping(path, {n: a.shape for n, a in values.items()}, mapping,
                             expected)
  variables = keras_layout.assemble(mapping, values.__getitem__,
                                    description=os.path.basename(path))
  return variant, variables, fold


def efficientnet_shapes(variant: str) -> dict:
  """Abstract variables of ``EfficientNet(include_film=False)`` for ``variant``."""
  v = VARIANTS[variant]
  net = EfficientNet(v.width_coefficient, v.depth_coefficient, include_film=False)
  return jax.eval_shape(lambda: net.init(jax.random.PRNGKey(0), jnp.zeros((1, 64, 64, 3))))


def save_converted(out_dir: str, variant: str, variables: Mapping, source: str,
                   folded: bool) -> None:
  """Writes ``out_dir/variables/`` (Orbax) and ``out_dir/efficientnet.json``."""
  out_dir = os.path.abspath(out_dir)
  if os.path.exists(os.path.join(out_dir, VARIABLES_DIR)):
    raise FileExistsError(f"{out_dir}/{VARIABLES_DIR} exists; choose an empty --out folder")
  os.makedirs(out_dir, exist_ok=True)
  checkpointer = ocp.StandardCheckpointer()
  checkpointer.save(os.path.join(out_dir, VARIABLES_DIR), dict(variables))
  checkpointer.wait_until_finished()
  with open(os.path.join(out_dir, METADATA_FILE), "w") as f:
    json.dump({"variant": variant, "source": os.path.abspath(source),
               "stem_rescaling_folded": folded}, f, indent=2)


def load_converted(weights_dir: str) -> dict:
  """``{"params", "batch_stats"}`` written by this module's CLI (numpy arrays)."""
  weights_dir = os.path.abspath(weights_dir)
  variables_dir = os.path.join(weights_dir, VARIABLES_DIR)
  if not os.path.isfile(os.path.join(weights_dir, METADATA_FILE)) or not os.path.isdir(
      variables_dir):
    raise FileNotFoundError(
        f"{weights_dir} is not a converted EfficientNet (expected {METADATA_FILE} and "
        f"{VARIABLES_DIR}/ written by python -m "
        "robotics_transformer.film_efficientnet.convert_keras)")
  variables = ocp.StandardCheckpointer().restore(variables_dir)
  missing = [c for c in ("params", "batch_stats") if c not in variables]
  if missing:
    raise ValueError(f"{variables_dir} lacks collections {missing}")
  return dict(variables)


def main(argv: list[str]) -> None:
  """The CLI (flags are defined only when this module runs as the program)."""
  del argv
  FLAGS = flags.FLAGS  # pylint: disable=invalid-name
  variant, variables, folded = convert_h5(FLAGS.h5, FLAGS.stem_rescaling)
  save_converted(FLAGS.out, variant, variables, FLAGS.h5, folded)
  print(f"wrote EfficientNet-{variant.upper()} (stem rescaling folded: {folded}) to "
        f"{FLAGS.out}")


if __name__ == "__main__":
  flags.DEFINE_string("h5", None, "Keras EfficientNet .h5 (e.g. efficientnetb3_notop.h5).")
  flags.DEFINE_string("out", None, "Output folder.")
  flags.DEFINE_enum("stem_rescaling", "auto", list(STEM_RESCALING_MODES),
                    "Fold Keras' extra Rescaling(1/sqrt(std)) into the stem variance: "
                    "auto-detect, or force.")
  flags.mark_flags_as_required(["h5", "out"])
  cli.run(main)
