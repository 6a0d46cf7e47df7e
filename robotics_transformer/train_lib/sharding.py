"""Data parallelism over a ``jax.sharding.Mesh`` of every device of every host.

The mesh has one axis, ``"data"``: batches are split along their first dimension over it
(the input pipeline places them so), the train state is replicated. Multi-host runs call
:func:`initialize_distributed` first (see docs/training_loop.md for the launch command).
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from absl import logging
from jax.sharding import Mesh, NamedSharding, PartitionSpec

BATCH_AXIS = "data"


def initialize_distributed() -> None:
  """``jax.distributed.initialize()`` when a multi-host launch is configured.

  Configured = the JAX coordinator variables (``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
  ``JAX_PROCESS_ID``) are set, or a cluster JAX detects itself (SLURM, TPU pods; enable with
  ``JAX_DISTRIBUTED_AUTO=1``). Single-process runs skip it.
  """
  if os.environ.get("JAX_COORDINATOR_ADDRESS"):
    jax.distributed.initialize(
        coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
        num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
        process_id=int(os.environ["JAX_PROCESS_ID"]))
  elif os.environ.get("JAX_DISTRIBUTED_AUTO") == "1":
    jax.distributed.initialize()
  else:
    return
  logging.info("jax.distributed: process %d of %d, %d local / %d global devices",
               jax.process_index(), jax.process_count(), jax.local_device_count(),
               jax.device_count())


def make_mesh() -> Mesh:
  """A 1-D ``("data",)`` mesh over all devices of all processes."""
  return Mesh(np.asarray(jax.devices()), (BATCH_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec())


def batch_sharded(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def check_batch_size(batch_size: int, mesh: Mesh, accumulation_steps: int) -> None:
  """Each device must get whole windows in every micro-batch."""
  devices = mesh.shape[BATCH_AXIS]
  if batch_size % (devices * accumulation_steps):
    raise ValueError(f"data.batch_size {batch_size} must be divisible by devices ({devices}) "
                     f"x train.accumulation_steps ({accumulation_steps})")


def abstract_with_sharding(tree: Any, sharding: NamedSharding) -> Any:
  """``jax.ShapeDtypeStruct`` leaves of ``tree`` (arrays or shape structs) with ``sharding``."""
  return jax.tree_util.tree_map(
      lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)
