"""Learning curves of a run: simulated success and token accuracy against the training step,
read from the run's ``logs/metrics.jsonl`` (``metric_writers``) and drawn as one PNG.

``sim/success`` (and ``sim/success/<skill>``) are the real-to-sim selection evaluations the loop
runs every ``sim_eval.every_steps``; each point's 95% Wilson interval needs its episode count,
which the record does not hold, so the caller passes ``episodes`` (``sim_eval.episodes``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence

import numpy as np

from robotics_transformer import stats


def read_metrics(path: str | os.PathLike) -> list[dict]:
  """The records of a ``metrics.jsonl``, in file order; a line cut by a killed run (not valid
  JSON) is skipped, as the writer isolates it."""
  records = []
  with open(path) as f:
    for line in f:
      try:
        records.append(json.loads(line))
      except json.JSONDecodeError:
        continue
  return records


def series(records: Sequence[Mapping], key: str) -> tuple[np.ndarray, np.ndarray]:
  """(steps [N], values [N]) of ``key``, one value per step (a step logged twice, as after a
  resume that repeats it, keeps its last value), sorted by step."""
  by_step = {int(r["step"]): float(r[key]) for r in records if key in r}
  steps = np.asarray(sorted(by_step), np.int64)
  return steps, np.asarray([by_step[s] for s in steps], np.float64)


def plot_learning_curves(records: Sequence[Mapping], path: str | os.PathLike,
                         episodes: int | None = None, title: str = "") -> str | None:
  """Writes the learning curves of ``records`` to ``path`` (PNG): simulated success (all
  skills, with 95% Wilson intervals when ``episodes`` is given, and each skill) and token
  accuracy (train, eval split). Returns ``path``, or None when no simulated evaluation was
  logged."""
  steps, success = series(records, "sim/success")
  if not len(steps):
    return None
  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use("Agg")
  from matplotlib import pyplot as plt  # pylint: disable=g-import-not-at-top
  fig, (ax_sim, ax_acc) = plt.subplots(1, 2, figsize=(11, 4))
  skills = sorted({k[len("sim/success/"):] for r in records for k in r
                   if k.startswith("sim/success/")})
  for skill in skills:
    ax_sim.plot(*series(records, f"sim/success/{skill}"), lw=0.8, alpha=0.6, label=skill)
  ax_sim.plot(steps, success, "k-o", lw=2, label="all")
  if episodes:
    bounds = [stats.wilson_interval(round(p * episodes), episodes) for p in success]
    ax_sim.fill_between(steps, [b[0] for b in bounds], [b[1] for b in bounds], color="k",
                        alpha=0.15, label="95% interval (all)")
  ax_sim.set(xlabel="training step", ylabel="simulated success", ylim=(-0.02, 1.02),
             title="real-to-sim selection episodes")
  ax_sim.legend(fontsize=7, loc="upper left")
  for key, label in (("train/accuracy", "train"), ("eval/accuracy", "eval split")):
    s, v = series(records, key)
    if len(s):
      ax_acc.plot(s, v, label=label)
  ax_acc.set(xlabel="training step", ylabel="action-token accuracy", ylim=(0, 1),
             title="token accuracy")
  ax_acc.legend(fontsize=8)
  if title:
    fig.suptitle(title)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return os.fspath(path)
