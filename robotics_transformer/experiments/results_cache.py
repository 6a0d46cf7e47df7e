"""One results cache for the comparison tables: their finished rows, keyed by a canonical config.

A comparison's JSON (``<out>/<table>.json``, ``evaluation.report.write_json``'s format) is its
cache::

    {"metadata": {<row name>: {"row": <name>, "config": <training config dict>,
                               "evaluation": <evaluation settings>, <row fields>...},
                  <table-level entry>: ...},
     "results": [<EvaluationResults.to_dict()> of every row]}

A row of an earlier run is reused when its key (:func:`config_key`) equals the key of a row
asked for. The key is the training config less the fields that change how a run is computed
or saved but not what it trains (:data:`IGNORED_FIELDS`), and, for a table keyed on its
evaluation, the evaluation settings the row's results depend on (episodes, seed, ...). A row
marked ``same_as`` reused another row's run: it is not a run of its own and never a cache
entry. Every ``paper_table.json`` written so far has this format (its rows have no
``evaluation``; the paper table is keyed on the training config alone) and is read back as is.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import ml_collections

from robotics_transformer.data import storage
from robotics_transformer.evaluation import core as evaluation
from robotics_transformer.evaluation import report
from robotics_transformer.sequence_agent import checkpointing

# Dotted config fields left out of the key: the run's name, its checkpoint cadence and the
# compute-only model fields (e.g. ``model.remat_layers``: memory, not the trained function).
IGNORED_FIELDS = ("name", "train.checkpoint_every_steps") + checkpointing.COMPUTE_ONLY_FIELDS


def config_key(config: ml_collections.ConfigDict | Mapping[str, Any],
               evaluation_settings: Mapping[str, Any] | None = None) -> str:
  """A row's key: canonical JSON (sorted keys) of its training ``config`` less
  :data:`IGNORED_FIELDS`, with ``evaluation_settings`` beside it when given.

  Args:
    config: the training config (a ConfigDict, or its ``to_dict()`` as read from JSON).
    evaluation_settings: JSON-able settings its results depend on (None: keyed on the
      training config alone; the key is then the config's canonical JSON itself).

  Equal keys are the same training run (e.g. the ``no_pretraining`` and ``rt1`` rows without
  ImageNet weights).
  """
  as_dict = json.loads(json.dumps(config.to_dict() if hasattr(config, "to_dict") else config))
  for dotted in IGNORED_FIELDS:
    *parents, leaf = dotted.split(".")
    node = as_dict
    for part in parents:
      node = node.get(part, {})
    node.pop(leaf, None)
  if evaluation_settings is None:
    return json.dumps(as_dict, sort_keys=True)
  return json.dumps({"config": as_dict, "evaluation": evaluation_settings}, sort_keys=True)


@contextlib.contextmanager
def locked(path: str) -> Iterator[None]:
  """Holds an exclusive lock on the table JSON at ``path`` (``<path>.lock``, ``flock``) so that
  processes writing rows into one table (e.g. two row lists run side by side on one machine)
  read and rewrite it one at a time."""
  with storage.exclusive(path + ".lock", f"the table {path}"):
    yield


def finished_rows(path: str, keyed_on_evaluation: bool = False) -> dict[str, dict]:
  """key -> row of the table JSON at ``path`` ({} when there is none).

  Each row is its metadata entry with ``results`` (an ``EvaluationResults``) added. Left out:
  rows marked ``same_as``, rows without a ``config`` and, when ``keyed_on_evaluation``, rows
  without ``evaluation`` settings (they cannot be matched).
  """
  if not os.path.exists(path):
    return {}
  with open(path) as f:
    saved = json.load(f)
  rows = {}
  for result in saved["results"]:
    meta = saved["metadata"].get(result["agent"])
    if not isinstance(meta, Mapping) or "config" not in meta or "same_as" in meta:
      continue  # a row that reused another's run is not a run of its own
    if keyed_on_evaluation and "evaluation" not in meta:
      continue
    results = evaluation.summarize(result["agent"], result["episodes"], result["max_steps"])
    key = config_key(meta["config"], meta["evaluation"] if keyed_on_evaluation else None)
    rows[key] = dict(meta, results=results)
  return rows


def write_rows(path: str, rows: Sequence[Mapping[str, Any]],
               table_metadata: Mapping[str, Any] | None = None) -> None:
  """Writes ``rows`` (each ``{"row": name, "results": EvaluationResults, ...}``) as the table
  JSON at ``path``, atomically (a killed run leaves the previous file whole).

  Args:
    path: the JSON file.
    rows: the rows, in table order; every field but ``results`` goes to the row's metadata.
    table_metadata: entries about the whole table, stored beside the rows' (their names must
      not be row names).

  Raises:
    ValueError: a table-level entry has a row's name, or two rows share a name.
  """
  names = [r["row"] for r in rows]
  if len(set(names)) != len(names):
    raise ValueError(f"rows: expected distinct names, got {names}")
  clash = sorted(set(table_metadata or {}) & set(names))
  if clash:
    raise ValueError(f"table_metadata: entries {clash} have the names of rows; expected "
                     f"names other than {names}")
  metadata = {r["row"]: {k: v for k, v in r.items() if k != "results"} for r in rows}
  metadata.update(table_metadata or {})
  tmp = path + ".tmp"
  report.write_json(tmp, [r["results"] for r in rows], metadata=metadata)
  os.replace(tmp, path)
