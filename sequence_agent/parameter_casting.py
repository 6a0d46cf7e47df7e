"""Parameters cast to the compute dtype once, before the steps, instead of inside every step.

A network computing in bfloat16 keeps its parameters in float32 and casts each one inside
the step that uses it (Flax's ``promote_dtype``). For inference the cast is the same every
step; on a GPU each cast feeding a cuDNN or cuBLAS call is a kernel of its own (the ``rt1``
bfloat16 policy step at batch 1 launches ~100 such converts among its ~720 kernels,
``benchmarks/results/policy_profile_h100.md``), and that step is bound by the host issuing
its kernels. :func:`cast_consumed_parameters` stores in the compute dtype exactly the leaves
whose every use in the traced step is a cast to it, so the step computes the same values
bit for bit (``tests/test_parameter_casting.py``); leaves used in float32 anywhere (batch-norm
statistics, normalisation constants) stay as they are. ``SequencePolicy.cast_variables`` offers
them; whether they shorten a step depends on the backend (its docstring).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.extend.core as jax_core
import numpy as np


def cast_only_leaves(fn: Callable[..., Any], variables: Any, args: tuple, dtype: Any
                     ) -> list[bool]:
  """Per leaf of ``variables`` (``jax.tree_util`` order): whether ``fn(variables, *args)`` uses
  it only through casts to ``dtype``, as its trace (the top-level jaxpr) shows."""
  leaves, treedef = jax.tree_util.tree_flatten(variables)
  traced = jax.make_jaxpr(lambda flat, *a: fn(jax.tree_util.tree_unflatten(treedef, flat), *a))
  jaxpr = traced(leaves, *args).jaxpr
  uses: dict[Any, list[Any]] = {v: [] for v in jaxpr.invars[:len(leaves)]}
  for eqn in jaxpr.eqns:
    for var in eqn.invars:
      if isinstance(var, jax_core.Var) and var in uses:
        uses[var].append(eqn)
  returned = {v for v in jaxpr.outvars if isinstance(v, jax_core.Var)}
  target = np.dtype(dtype)
  return [bool(eqns) and var not in returned and all(
      e.primitive.name == "convert_element_type" and np.dtype(e.params["new_dtype"]) == target
      for e in eqns) for var, eqns in uses.items()]


def cast_consumed_parameters(fn: Callable[..., Any], variables: Any, args: tuple,
                             dtype: Any) -> Any:
  """``variables`` with each leaf that ``fn(variables, *args)`` only casts to ``dtype`` stored
  in ``dtype`` (:func:`cast_only_leaves`); the others unchanged. ``fn`` then returns the same
  values with either tree.

  Args:
    fn: ``fn(variables, *args)``, e.g. a policy's pure step.
    variables: a pytree of arrays.
    args: example arguments of ``fn`` after the variables (only their shapes and dtypes
      matter).
    dtype: the compute dtype (e.g. ``jnp.bfloat16``).
  """
  leaves, treedef = jax.tree_util.tree_flatten(variables)
  flags = cast_only_leaves(fn, variables, args, dtype)
  return jax.tree_util.tree_unflatten(
      treedef, [leaf.astype(dtype) if cast else leaf for leaf, cast in zip(leaves, flags)])
