"""XLA compiler options of the jitted train step, per backend.

On the CPU backend, XLA (jaxlib 0.10) hands every convolution to a YNNPACK library fusion of its
own (library fusion type ``INDIVIDUAL_CONVOLUTION``, on by default with ``DOT``, ``REDUCE`` and
``INDIVIDUAL_DOT``). At the tiny EfficientNet's shapes (1 x 1 convolutions of 8-80 channels over
48 frames of up to 48 x 48, their input and kernel gradients, the 3 x 3 stem) the convolutions
took 66.7 ms of the tiny train step's 411 ms of kernel time (profiled, summed over the 2
threads), against 16.4 ms left to XLA's own emitters (Eigen); the whole step was
1.03-1.14x faster without them (docs/training.md, "Where the CPU step goes, and YNNPACK's
convolutions"). :func:`train_step_compiler_options` therefore keeps the other three YNNPACK
fusion types and drops that one. Only the kernels change: the arithmetic is the
same up to float summation order.

An XLA that does not know the option or its values (another jaxlib) gets no options, so the
step compiles with that XLA's defaults.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

YNN_FUSION_OPTION = "xla_cpu_experimental_ynn_fusion_type"
# jaxlib 0.10's CPU default less INDIVIDUAL_CONVOLUTION (module docstring).
CPU_YNN_FUSION_TYPES = ("LIBRARY_FUSION_TYPE_DOT", "LIBRARY_FUSION_TYPE_REDUCE",
                        "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT")


def cpu_options() -> dict[str, str]:
  """The CPU backend's options (module docstring), whether or not this XLA accepts them."""
  return {YNN_FUSION_OPTION: ",".join(CPU_YNN_FUSION_TYPES)}


@functools.cache
def _accepted_on_cpu() -> bool:
  """Whether this XLA:CPU compiles a trivial program with :func:`cpu_options`."""
  try:
    jax.jit(lambda x: x + 1, backend="cpu").lower(np.zeros(1, np.float32)).compile(
        compiler_options=cpu_options())
  except Exception:  # pylint: disable=broad-except
    # An XLA without the option or its enum values (INVALID_ARGUMENT, type varies by version).
    return False
  return True


def train_step_compiler_options(backend: str | None = None) -> dict[str, str]:
  """``compiler_options`` for ``jax.jit`` of a train step on ``backend`` (default: JAX's).

  ``cpu_options()`` on "cpu" when this XLA accepts them; ``{}`` (XLA's defaults) on any other
  backend or an XLA that does not.
  """
  backend = backend or jax.default_backend()
  if backend != "cpu" or not _accepted_on_cpu():
    return {}
  return cpu_options()
