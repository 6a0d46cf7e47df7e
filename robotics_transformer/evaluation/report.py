"""Reports of evaluation results: a Table-2-like text table, JSON, a bar chart (PNG) and
episode videos (the paper's Table 2 / Fig. 5 equivalents; no TF counterpart)."""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence

import numpy as np

from robotics_transformer.evaluation.core import EvaluationResults
from robotics_transformer.evaluation.outcomes import FAILURE_MODES
from robotics_transformer.stats import Rate

SUITE_TITLES = {"seen": "Seen Tasks", "unseen": "Unseen Tasks", "distractors": "Distractors",
                "backgrounds": "Backgrounds"}


def rate_cell(rate: Rate) -> str:
  """A success rate as a table cell: "rate [low, high] (n=episodes)" in whole percent, the
  bracket its 95% interval (``stats.Rate``); "-" when it has no episodes."""
  if not rate.episodes:
    return "-"
  return f"{100 * rate.rate:.0f} [{100 * rate.low:.0f}, {100 * rate.high:.0f}] (n={rate.episodes})"


def _markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
  lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
  lines += ["| " + " | ".join(r) + " |" for r in rows]
  return "\n".join(lines)


def _suite_names(results: Sequence[EvaluationResults]) -> list[str]:
  return list(dict.fromkeys(s for r in results for s in r.suites))


def overall_table(results: Sequence[EvaluationResults]) -> str:
  """Table 2: one row per agent, one column per suite: success % [95% CI] (episodes)."""
  suites = _suite_names(results)
  rows = [[r.agent] + [rate_cell(r.suites[s]["rate"]) if s in r.suites else "-" for s in suites]
          for r in results]
  return _markdown(["Model"] + [SUITE_TITLES.get(s, s) for s in suites], rows)


def detail_table(results: Sequence[EvaluationResults]) -> str:
  """Per suite level and skill, one column per agent."""
  keys = list(dict.fromkeys((s, lv, sk) for r in results for s, d in r.suites.items()
                            for lv, ld in d["levels"].items() for sk in ld["skills"]))
  rows = []
  for s, lv, sk in keys:
    row = [s, lv, sk]
    for r in results:
      level = r.suites.get(s, {}).get("levels", {}).get(lv)
      row.append(rate_cell(level["skills"][sk]) if level and sk in level["skills"] else "-")
    rows.append(row)
  return _markdown(["suite", "level", "skill"] + [r.agent for r in results], rows)


def failure_table(results: Sequence[EvaluationResults]) -> str:
  """Failure-mode counts per agent and suite level."""
  rows = []
  for r in results:
    for s, d in r.suites.items():
      for lv, ld in d["levels"].items():
        rows.append([r.agent, s, lv] + [str(ld["failure_modes"][m]) for m in FAILURE_MODES])
  return _markdown(["agent", "suite", "level"] + list(FAILURE_MODES), rows)


def text_report(results: Sequence[EvaluationResults]) -> str:
  """All three tables (success in %, 95% Wilson intervals, episode counts)."""
  return "\n\n".join([
      "Success rate % [95% CI] (episodes), skill-weighted:", overall_table(results),
      "Per level and skill:", detail_table(results),
      "Failure modes (episodes):", failure_table(results)])


def write_json(path: str, results: Sequence[EvaluationResults], metadata: dict | None = None
               ) -> None:
  """``{"metadata": ..., "results": [EvaluationResults.to_dict(), ...]}``."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  with open(path, "w") as f:
    json.dump({"metadata": metadata or {}, "results": [r.to_dict() for r in results]}, f,
              indent=1)


def bar_chart(path: str, results: Sequence[EvaluationResults], title: str = "") -> None:
  """Grouped bars (suites x agents) of success with 95% error bars, saved as PNG."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  suites = _suite_names(results)
  width = 0.8 / max(1, len(results))
  fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(suites), 3.6))
  x = np.arange(len(suites))
  for i, r in enumerate(results):
    rates = [r.suites[s]["rate"] if s in r.suites else Rate(0, 0, 0.0, 0.0, 0.0)
             for s in suites]
    value = np.asarray([100 * (q.rate if q.episodes else 0.0) for q in rates])
    err = np.asarray([[100 * max(0.0, q.rate - q.low) if q.episodes else 0.0 for q in rates],
                      [100 * max(0.0, q.high - q.rate) if q.episodes else 0.0 for q in rates]])
    ax.bar(x + (i - (len(results) - 1) / 2) * width, value, width, yerr=err, capsize=3,
           label=r.agent)
  ax.set_xticks(x, [SUITE_TITLES.get(s, s) for s in suites])
  ax.set_ylabel("success rate (%)")
  ax.set_ylim(0, 105)
  ax.set_title(title)
  ax.legend(fontsize=8)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=120)
  plt.close(fig)


def folder_name(agent: str) -> str:
  """A folder name for an agent's name: runs of characters other than letters, digits, '.'
  and '-' become one '_' ("RT-1 (tiny)" -> "RT-1_tiny")."""
  return re.sub(r"[^A-Za-z0-9.-]+", "_", agent).strip("_") or "agent"


def write_videos(out_dir: str, result: EvaluationResults, ext: str = "gif",
                 fps: float = 3.0) -> list[str]:
  """One video per (suite, skill) of ``result`` under ``out_dir/<agent>/``; returns paths."""
  from robotics_transformer.sim.video import write_video
  agent_dir = os.path.join(out_dir, folder_name(result.agent))
  return [write_video(os.path.join(agent_dir, f"{suite}_{skill}.{ext}"), frames, fps)
          for (suite, skill), frames in sorted(result.videos.items())]
