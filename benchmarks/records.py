"""Where a benchmark's Markdown record goes: stdout, an optional ``--out`` file (rewritten) and
an optional notes file (appended, e.g. ``NOTES`` = this repo's WORKSPACE_NOTES.md)."""

from __future__ import annotations

import os

NOTES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     "WORKSPACE_NOTES.md")


def publish(record: str, out: str | None = None, notes: str | None = None) -> None:
  """Prints ``record``, writes it to ``out`` and appends it to ``notes`` (each if given)."""
  print(record)
  if out:
    with open(out, "w") as f:
      f.write(record)
  if notes:
    with open(notes, "a") as f:
      f.write(record)
