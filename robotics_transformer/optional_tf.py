"""TensorFlow as an optional extra: imported only by what truly needs it, with a clear error.

TensorFlow is not a dependency of the package (``pip install -e .``); ``pip install -e ".[tf]"``
adds it. Only reading TensorFlow checkpoints (``checkpoints.convert_tf``) and the
``savedmodel:`` instruction encoder (``sim.embeddings.SavedModelEncoder``) import it.
"""

from __future__ import annotations

import importlib
from types import ModuleType

INSTALL_HINT = 'pip install -e ".[tf]"'


def import_tensorflow(needed_by: str) -> ModuleType:
  """Returns the ``tensorflow`` module; raises ImportError naming ``needed_by`` and the extra."""
  try:
    return importlib.import_module("tensorflow")
  except ImportError as e:
    raise ImportError(f"{needed_by} needs TensorFlow, an optional extra that is not installed "
                      f"({type(e).__name__}: {e}); install it with: {INSTALL_HINT}") from e
