"""Runs Python subprocesses in which TensorFlow is not importable (as in a venv without it).

A ``sitecustomize.py`` on ``PYTHONPATH`` wraps every finder on ``sys.meta_path`` so that
``tensorflow`` (and Keras and the other packages only TensorFlow pulls in) are not found:
``import tensorflow`` raises ``ModuleNotFoundError``, ``importlib.util.find_spec("tensorflow")``
is None (flax and etils probe TensorFlow that way) and ``importlib.metadata`` does not list its
distribution, as when it is not installed. Child processes inherit it. ``tensorflow_datasets``
and ``tensorflow_metadata`` are other packages and stay importable.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

# Modules and distributions of TensorFlow and of the packages only TensorFlow needs here (pip
# show's Required-by lists only tensorflow-cpu or keras): a venv without the 'tf' extra lacks
# them too.
HIDDEN_MODULES = ("tensorflow", "keras", "gast", "astunparse", "pasta", "flatbuffers", "clang",
                  "namex", "optree")
HIDDEN_DISTRIBUTIONS = ("tensorflow", "tensorflow-cpu", "keras", "gast", "astunparse",
                        "google-pasta", "flatbuffers", "libclang", "namex", "optree")

SITECUSTOMIZE = f'''
import importlib.abc
import re
import sys

_MODULES = {HIDDEN_MODULES!r}
_DISTRIBUTIONS = {HIDDEN_DISTRIBUTIONS!r}


def _hidden(name):
  return name.split(".")[0] in _MODULES


def _hidden_distribution(dist):
  name = dist.metadata["Name"] or ""
  return re.sub(r"[-_.]+", "-", name).lower() in _DISTRIBUTIONS


class _HideTensorFlow(importlib.abc.MetaPathFinder):
  def __init__(self, inner):
    self._inner = inner

  def find_spec(self, name, path=None, target=None):
    if _hidden(name):
      return None
    return self._inner.find_spec(name, path, target)

  def find_distributions(self, *args, **kwargs):
    find = getattr(self._inner, "find_distributions", None)
    if find is None:
      return iter(())
    return (d for d in find(*args, **kwargs) if not _hidden_distribution(d))

  def invalidate_caches(self):
    if hasattr(self._inner, "invalidate_caches"):
      self._inner.invalidate_caches()


sys.meta_path[:] = [_HideTensorFlow(f) if hasattr(f, "find_spec") else f for f in sys.meta_path]
'''


def env_without_tensorflow(tmp_path: pathlib.Path) -> dict[str, str]:
  """The environment of a subprocess that cannot import TensorFlow (writes its sitecustomize)."""
  site_dir = tmp_path / "hide_tensorflow_site"
  site_dir.mkdir(exist_ok=True)
  (site_dir / "sitecustomize.py").write_text(SITECUSTOMIZE)
  env = dict(os.environ)
  env["PYTHONPATH"] = os.pathsep.join(
      p for p in (str(site_dir), env.get("PYTHONPATH", "")) if p)
  env.setdefault("JAX_PLATFORMS", "cpu")
  return env


def run_without_tensorflow(args: list[str], tmp_path: pathlib.Path, timeout: float,
                           cwd: str | None = None) -> subprocess.CompletedProcess:
  """Runs ``python *args`` without TensorFlow; fails the test with its output if it fails."""
  proc = subprocess.run([sys.executable, *args], env=env_without_tensorflow(tmp_path),
                        capture_output=True, text=True, timeout=timeout, cwd=cwd)
  assert proc.returncode == 0, (f"python {' '.join(args)[:200]} exited {proc.returncode}\n"
                                f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-5000:]}")
  return proc
