"""Checking and applying a name -> variable mapping (shared by the TF and RT-1-X converters).

A mapping sends every source variable name to a ``Target`` (``keras_layout.Target``: collection,
path and layout change) or to ``None`` (a variable the converted model does not hold). Before
any value is read, ``check_mapping`` compares the source's names and shapes with the mapping and
with the shapes the model expects, and reports every problem at once.

``check_mapping``, ``assemble``, ``MappingError`` and ``target_key`` live in
``film_efficientnet.keras_layout`` (so the EfficientNet's own Keras converter needs nothing of
this package) and are this module's names too; this module adds the shapes of a config's whole
network (``expected_variable_shapes``).
"""

from __future__ import annotations

import jax
import ml_collections

from robotics_transformer import models
from robotics_transformer.film_efficientnet.keras_layout import (  # pylint: disable=unused-import
    MappingError, Target, assemble, check_mapping, flat_leaves, target_key)


def expected_variable_shapes(model_config: ml_collections.ConfigDict) -> dict[str, tuple]:
  """``"params/a/b" -> shape`` of every variable of the config's network (nothing allocated)."""
  network = models.build_network(model_config)
  shapes = jax.eval_shape(
      lambda: models.init_variables(network, model_config, jax.random.PRNGKey(0)))
  return flat_leaves(shapes)
