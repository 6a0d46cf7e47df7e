"""Loads a script of benchmarks/ (not a package) as a module, for the tests of its logic."""

import contextlib
import importlib.util
import os
import sys

BENCHMARKS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                          "benchmarks")


@contextlib.contextmanager
def benchmark_module(name: str):
  """``benchmarks/<name>.py`` as a module for the duration of the context (with benchmarks/ on
  ``sys.path``, as when the script runs, for its ``records`` import)."""
  sys.path.insert(0, BENCHMARKS)
  spec = importlib.util.spec_from_file_location(f"{name}_under_test",
                                                os.path.join(BENCHMARKS, f"{name}.py"))
  module = importlib.util.module_from_spec(spec)
  sys.modules[spec.name] = module   # dataclasses look their module up while the file runs
  try:
    spec.loader.exec_module(module)
    yield module
  finally:
    del sys.modules[spec.name]
    sys.path.remove(BENCHMARKS)
