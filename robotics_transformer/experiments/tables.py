"""The comparison tables' writers: ``<out>/<stem>.md`` (the table, with the rows that failed
listed under it), ``<stem>.png`` (grouped success bars, optional) and ``<stem>.json`` (the
rows; the table's results cache, ``results_cache``), rewritten after every row so that a killed
run leaves a partial table. The cell formats shared by the tables are here too; success cells
are ``evaluation.report.rate_cell``'s.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax

from robotics_transformer.evaluation import report
from robotics_transformer.experiments import results_cache

Row = Mapping[str, Any]   # {"row": name, "results": EvaluationResults, <fields>...}


def device_name() -> str:
  """This process's accelerator as a row records it: ``<device kind> x <device count>``."""
  return f"{jax.devices()[0].device_kind} x {jax.device_count()}"


def run_header(title: str, scale: str, data: str, argv: Sequence[str] | None = None) -> str:
  """The tables' first line: ``#### <title>: <date>, scale <scale>, <device kind> x <device
  count>, <platform>; <data>; `<command line>``` (``argv``: default ``sys.argv``)."""
  command = " ".join(sys.argv if argv is None else argv)
  return (f"#### {title}: {time.strftime('%Y-%m-%d')}, scale {scale}, {device_name()}, "
          f"{platform.platform()}; {data}; `{command}`")


def device_note(rows: Sequence[Row], current: str) -> str:
  """A line naming the rows' devices (their ``device`` entries) when a row was measured on
  another device than ``current`` (this run's, the header's) or did not record one: the one
  device of them all, else each row's; "" when every row was measured on ``current``. Times
  (train wall, inference ms) compare only between rows of one device; success rates and token
  metrics do not depend on it."""
  devices = {r["row"]: r.get("device") for r in rows}
  if all(d == current for d in devices.values()):
    return ""
  distinct = set(devices.values())
  if len(distinct) == 1 and None not in distinct:
    return (f"Every row was measured on {distinct.pop()}; the header names this run's device "
            f"({current}).\n")
  listed = "; ".join(f"{name}: {d or 'not recorded'}" for name, d in devices.items())
  return (f"Rows measured on more than one device ({listed}); the header names this run's. "
          "Times compare only between rows of one device.\n")


def token_cell(metrics: Mapping[str, float], separator: str = " / ") -> str:
  """Held-out action-token metrics as a cell: "accuracy %<separator>cross-entropy" (e.g.
  "50.0% / 2.00"), "-" for a missing cross-entropy, "-" alone without an accuracy."""
  if "accuracy" not in metrics:
    return "-"
  cross_entropy = metrics.get("cross_entropy")
  return (f"{100 * metrics['accuracy']:.1f}%{separator}"
          + ("-" if cross_entropy is None else f"{cross_entropy:.2f}"))


@dataclasses.dataclass(frozen=True)
class TableWriter:
  """Writes one comparison's outputs (module docstring).

  Attributes:
    out: the output folder.
    stem: the files' name (``<stem>.md``, ``.png``, ``.json``).
    header: the table's first line (:func:`run_header`).
    markdown: (finished rows, header) -> the Markdown table.
    chart_title: the PNG's title (None: no PNG).
    metadata: table-level JSON entries (names other than the rows').
  """
  out: str
  stem: str
  header: str
  markdown: Callable[[list[Row], str], str]
  chart_title: str | None = None
  metadata: Mapping[str, Any] = dataclasses.field(default_factory=dict)

  @property
  def json_path(self) -> str:
    """The table JSON: its results cache."""
    return os.path.join(self.out, f"{self.stem}.json")

  def write(self, done: Sequence[Row], failed: Mapping[str, str],
            earlier: Sequence[Row] = ()) -> str:
    """Rewrites the outputs and returns the Markdown.

    Args:
      done: the rows of this run, in table order.
      failed: row name -> error of the rows that failed: listed under the table, left out of
        the JSON (so a rerun retries them).
      earlier: finished rows of a previous run that this one did not ask for: kept in the
        JSON only (nothing finished is lost).
    """
    table = self.markdown(list(done), self.header) if done else (
        self.header + "\n\nNo row finished.\n")
    if failed:
      table += "\nFailed rows (not in the table; a rerun retries them):\n\n" + "".join(
          f"- {name}: {error}\n" for name, error in failed.items())
    os.makedirs(self.out, exist_ok=True)
    with open(os.path.join(self.out, f"{self.stem}.md"), "w") as f:
      f.write(table)
    if done and self.chart_title is not None:
      report.bar_chart(os.path.join(self.out, f"{self.stem}.png"),
                       [r["results"] for r in done], title=self.chart_title)
    saved = list(done) + list(earlier)
    if saved:
      results_cache.write_rows(self.json_path, saved, self.metadata)
    return table
