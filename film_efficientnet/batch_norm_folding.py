"""Folds the FiLM-EfficientNet's inference BatchNorms into the convolutions before them.

At inference a BatchNorm is a per-channel affine map of its input::

    bn(y) = (y - mean) / sqrt(var + eps) * scale + bias = y * s + (bias - mean * s),
    s = scale / sqrt(var + eps),

and the convolution ``y = conv(x, W)`` it follows is linear in ``W``'s output channels, so
``bn(conv(x, W)) = conv(x, W * s) + (bias - mean * s)``: one convolution with a bias and no
normalisation pass (issue 20's inference lever). :func:`fold_batch_norm` rewrites the
variables accordingly; ``EfficientNet(fold_batch_norm=True)`` (and every network that passes
the attribute down, ``TransformerNetwork`` included) is the module that uses them. The stem's
input normalisation is left as it is: with the original's explicit zero padding, folding it
into the stem kernel would change the padded border.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from robotics_transformer.film_efficientnet.film_efficientnet_encoder import BN_EPSILON

# Convolution -> the BatchNorm right after it, as EfficientNet / MBConvBlock name them.
CONV_BATCH_NORMS = {"stem_conv": "stem_bn", "expand_conv": "expand_bn", "dwconv": "bn",
                    "project_conv": "project_bn", "top_conv": "top_bn"}


def fold_conv_batch_norm(kernel: Any, scale: Any, bias: Any, mean: Any, var: Any,
                         epsilon: float = BN_EPSILON) -> tuple[np.ndarray, np.ndarray]:
  """(kernel [..., C] float32, bias [C] float32) of the convolution that equals ``kernel``'s
  followed by an inference BatchNorm (``scale``, ``bias``, ``mean``, ``var``, each [C]).

  The last kernel axis is the output channel: HWIO kernels and the depthwise [k, k, 1, C] alike.
  Computed in float64, then rounded once.
  """
  kernel = np.asarray(kernel, np.float64)
  s = np.asarray(scale, np.float64) / np.sqrt(np.asarray(var, np.float64) + epsilon)
  if s.shape != kernel.shape[-1:]:
    raise ValueError(f"BatchNorm of {s.shape[0] if s.ndim == 1 else s.shape} channels after a "
                     f"kernel of shape {kernel.shape} (expected {kernel.shape[-1]} channels)")
  folded_bias = np.asarray(bias, np.float64) - np.asarray(mean, np.float64) * s
  return (kernel * s).astype(np.float32), folded_bias.astype(np.float32)


def fold_batch_norm(variables: Mapping[str, Any], epsilon: float = BN_EPSILON
                    ) -> tuple[dict[str, Any], int]:
  """(the variables of the folded network, the number of BatchNorms folded).

  Every sub-tree of ``variables["params"]`` holding a pair of ``CONV_BATCH_NORMS`` (the conv's
  ``kernel``, the BatchNorm's ``scale``/``bias``) with the BatchNorm's ``mean``/``var`` at the
  same path of ``variables["batch_stats"]`` is rewritten: the conv gets the folded kernel and a
  ``bias``, the BatchNorm leaves both collections. Everything else is returned as it is (as
  numpy arrays where folded). ``variables`` is not modified.

  Raises:
    ValueError: a BatchNorm without its moving statistics, or already-folded variables (a conv
      of a pair that has a bias).
  """
  if "params" not in variables:
    raise ValueError(f"variables have no 'params' collection (got {list(variables)})")
  params, stats, count = _fold(variables["params"], variables.get("batch_stats", {}), (),
                               epsilon)
  out = dict(variables)
  out["params"], out["batch_stats"] = params, stats
  return out, count


def _fold(params: Mapping[str, Any], stats: Mapping[str, Any], path: tuple[str, ...],
          epsilon: float) -> tuple[dict, dict, int]:
  params, stats = dict(params), dict(stats)
  count = 0
  for conv, bn in CONV_BATCH_NORMS.items():
    if conv not in params or bn not in params:
      continue
    where = "/".join(path + (bn,))
    if bn not in stats or not {"mean", "var"} <= set(stats[bn]):
      raise ValueError(f"batch_stats/{where}: missing the BatchNorm's mean/var (needed to fold "
                       f"it into {conv})")
    if "bias" in params[conv]:
      raise ValueError(f"params/{'/'.join(path + (conv,))} already has a bias: these variables "
                       "look folded already")
    kernel, bias = fold_conv_batch_norm(params[conv]["kernel"], params[bn]["scale"],
                                        params[bn]["bias"], stats[bn]["mean"], stats[bn]["var"],
                                        epsilon)
    params[conv] = {**params[conv], "kernel": kernel, "bias": bias}
    del params[bn], stats[bn]
    count += 1
  for key, value in list(params.items()):
    if isinstance(value, Mapping) and key not in CONV_BATCH_NORMS:
      params[key], sub_stats, n = _fold(value, stats.get(key, {}), path + (key,), epsilon)
      if sub_stats:
        stats[key] = sub_stats
      else:  # every BatchNorm below was folded: the folded network has no statistics there
        stats.pop(key, None)
      count += n
  return params, stats, count
