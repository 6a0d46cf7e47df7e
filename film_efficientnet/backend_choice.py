"""One rule for the EfficientNet's "auto" formulations (depthwise convolution, bilinear resize):
an explicit choice is checked against the known ones, "auto" becomes the CPU backend's choice
or every other backend's, so the arithmetic is the same and only its lowering differs."""

from __future__ import annotations

import jax


def resolve(what: str, choice: str, choices: tuple[str, ...], on_cpu: str, elsewhere: str) -> str:
  """``choice`` (one of ``choices``, which include "auto"), with "auto" replaced by ``on_cpu``
  on the CPU backend and by ``elsewhere`` on any other; ``what`` names the option in the
  error raised for an unknown choice."""
  if choice not in choices:
    raise ValueError(f"{what}: expected one of {choices}, got {choice!r}")
  if choice == "auto":
    return on_cpu if jax.default_backend() == "cpu" else elsewhere
  return choice
