"""The rows of the paper's model comparison (Table 2 + App. D.4) and of its data ablations
(Table 7), and the table they fill (``benchmarks/paper_table.py`` runs them).

Rows are ``configs/ablations.py`` rows, or Table 7's data ablations of RT-1: ``data:P`` trains
on the first P% of the training episodes (the collection schedule runs every task once per
round, so a prefix keeps every task and cuts demos per task evenly: with equally frequent
tasks, the paper's cap on the largest tasks is this uniform cut) and ``tasks:P`` keeps P% of
the tasks with all their demos (the others' instructions go to
``data.held_out_instructions``; all tasks are equally frequent here, so "the least frequent"
are the last ones of the task list). Every row trains on the demos' ``train[:95%]`` (its share
of it) and is scored on the held-out ``train[95%:]``.
"""

from __future__ import annotations

import dataclasses
import types
from collections.abc import Mapping, Sequence
from typing import Any

import ml_collections
import tensorflow_datasets as tfds

from robotics_transformer.configs import ablations
from robotics_transformer.data import config as data_config
from robotics_transformer.evaluation import report
from robotics_transformer.experiments import row_runner, row_training, tables
from robotics_transformer.sim import suites

SUITES = ("seen", "unseen", "distractors", "backgrounds")
# The paper's App. D.4 table (seen, unseen, distractors, backgrounds, inference ms).
PAPER = {
    "gato": (65, 52, 43, 35, 129), "bcz": (72, 19, 47, 41, 5.3), "bcz_xl": (56, 43, 23, 35, 5.9),
    "rt1": (97, 76, 83, 59, 15), "small_transformer": (89, 62, 77, 53, 13.5),
    "no_pretraining": (84, 43, 60, 41, 15), "continuous_actions": (68, 43, 37, 35, 16),
    "autoregressive_actions": (85, 71, 67, 65, 36), "no_history": (82, 62, 50, 59, 15),
    # Table 7 (seen, unseen, distractors, backgrounds; no timing).
    "data:100": (97, 76, 83, 59), "data:51": (71, 52, 39, 59), "data:37": (55, 57, 35, 47),
    "data:22": (59, 14, 31, 41), "tasks:75": (86, 67, 42, 53),
}
TRAIN_PERCENT = 95  # train[:95%] / eval train[95%:]
DEMOS_LABEL = "demos"  # the demos' label in every row's data mixture


@dataclasses.dataclass(frozen=True)
class Run:
  """One table row: a model row of ``ablations.ROWS`` on a share of the demos."""
  name: str
  model_row: str = "rt1"
  data_percent: int = 100
  task_percent: int = 100


def parse_run(name: str) -> Run:
  """``<ablations row>``, ``data:P`` or ``tasks:P`` (module docstring)."""
  if name in ablations.ROWS:
    return Run(name, model_row=name)
  kind, _, percent = name.partition(":")
  if kind not in ("data", "tasks") or not percent.isdigit() or not 0 < int(percent) <= 100:
    raise ValueError(f"unknown row {name!r}: expected one of {list(ablations.ROWS)}, data:P "
                     "or tasks:P with 0 < P <= 100")
  key = "data_percent" if kind == "data" else "task_percent"
  return Run(name, **{key: int(percent)})


def parse_runs(rows: str) -> list[Run]:
  """A comma list of row names (:func:`parse_run`), or "all" (every ``ablations.ROWS`` row)."""
  return [parse_run(r) for r in (ablations.ROWS if rows == "all" else rows.split(","))]


def eval_suites(task_spec: str) -> dict[str, dict[str, list]]:
  """suite -> level -> tasks, keeping the skills that ``task_spec`` trains."""
  skills = {t.skill for t in suites.parse_tasks(task_spec)}
  out = {}
  for name in SUITES:
    levels = {lv: [t for t in tasks if t.skill in skills]
              for lv, tasks in suites.suite(name).items()}
    levels = {lv: tasks for lv, tasks in levels.items() if tasks}
    if levels:
      out[name] = levels
  return out


def held_out_episodes(num_demos: int) -> int:
  """Episodes in the held-out split ``train[95%:]`` of ``num_demos`` demos, as TFDS reads it."""
  instruction = tfds.core.ReadInstruction.from_spec(f"train[{TRAIN_PERCENT}%:]")
  absolute = instruction.to_absolute({"train": types.SimpleNamespace(num_examples=num_demos)})
  return sum((a.to if a.to is not None else num_demos) - (a.from_ or 0) for a in absolute)


def training_config(run: Run, scale: row_training.Scale, dataset_dir: str, *, steps: int = 0,
                    batch_size: int = 0, seed: int = 0, pretrained_efficientnet: str = "",
                    checkpoint_every: int = 0) -> ml_collections.ConfigDict:
  """The row's training config on the demos in ``dataset_dir`` (its share of episodes / tasks;
  the other arguments as ``row_training.training_config``'s)."""
  train_percent = max(1, round(TRAIN_PERCENT * run.data_percent / 100))
  datasets = {DEMOS_LABEL: data_config.dataset_config(
      dataset_dir, train_split=f"train[:{train_percent}%]",
      eval_split=f"train[{TRAIN_PERCENT}%:]")}
  tasks = suites.parse_tasks(scale.tasks)
  kept = max(1, round(len(tasks) * run.task_percent / 100))
  return row_training.training_config(
      run.model_row, scale, datasets, steps=steps, batch_size=batch_size, seed=seed,
      pretrained_efficientnet=pretrained_efficientnet,
      held_out_instructions=[t.instruction for t in tasks[kept:]],
      checkpoint_every=checkpoint_every)


def trained_demos_dir(rows: Mapping[str, Mapping[str, Any]]) -> str | None:
  """The demos folder that the finished ``rows`` (``results_cache.finished_rows``) trained on:
  their configs' ``data.datasets["demos"].dataset``. A row's key holds that absolute path, so
  rebuilding the table elsewhere (another ``--out``, another machine) needs it. None without
  rows; raises ValueError when they trained on different folders."""
  folders = {r["config"]["data"]["datasets"][DEMOS_LABEL]["dataset"] for r in rows.values()
             if DEMOS_LABEL in r["config"]["data"]["datasets"]}
  if len(folders) > 1:
    raise ValueError(f"the rows trained on different demo folders: {sorted(folders)}")
  return folders.pop() if folders else None


def row_spec(run: Run, out: str, scale: row_training.Scale, dataset_dir: str,
             **training) -> row_runner.RowSpec:
  """``run``'s row in ``<out>/<row>`` (``training``: :func:`training_config`'s overrides)."""
  return row_runner.RowSpec(run.name, training_config(run, scale, dataset_dir, **training),
                            row_runner.row_workdir(out, run.name))


def held_out_metrics(policy, config: ml_collections.ConfigDict) -> dict[str, float]:
  """Action-token accuracy / cross-entropy on the demos' eval split (``train[95%:]``), and the
  windows' last frames with the demo's actions fed against the network's own
  (``row_training.offline_metrics(fed_back=True)``)."""
  return row_training.offline_metrics(policy, config, config.data.datasets, fed_back=True)


def _paper_cell(row: str) -> str:
  if row == "no_token_learner":
    return "not in the paper's tables"
  paper = PAPER.get(row)
  return " / ".join(f"{v:g}" for v in paper) if paper else "not in the paper"


def ordering_verdict(ours_a, ours_b, paper_a: float, paper_b: float) -> str:
  """Whether the paper's order of rows a and b on one suite holds here.

  Args:
    ours_a, ours_b: our ``stats.Rate`` of each row.
    paper_a, paper_b: the paper's success % of each row.

  Returns:
    "holds" (same order, 95% intervals disjoint), "holds, intervals overlap" (same order of the
    point estimates), "tie, intervals overlap" (equal estimates), "reversed, intervals overlap"
    or "reversed" (disjoint); "paper ties" when the paper's numbers are equal.
  """
  if paper_a == paper_b:
    return "paper ties"
  if ours_a.rate == ours_b.rate:
    return "tie, intervals overlap"
  same = (ours_a.rate > ours_b.rate) == (paper_a > paper_b)
  disjoint = ours_a.low > ours_b.high or ours_b.low > ours_a.high
  return ("holds" if same else "reversed") + ("" if disjoint else ", intervals overlap")


def orderings_markdown(rows: Sequence[Mapping[str, Any]], reference: str = "rt1") -> str:
  """The paper's orderings of ``reference`` against every other row with paper numbers, per
  suite, as a table: the paper's two numbers, ours (rate cells) and :func:`ordering_verdict`;
  "" when ``reference`` or another comparable row is missing."""
  by_name = {r["row"]: r for r in rows if not r.get("same_as")}
  if reference not in by_name or reference not in PAPER:
    return ""
  others = [name for name in by_name if name != reference and name in PAPER]
  if not others:
    return ""
  ref = by_name[reference]
  lines = [f"| {reference} vs | suite | paper | ours | the paper's order here |",
           "| --- | --- | --- | --- | --- |"]
  for name in others:
    for i, suite in enumerate(SUITES):
      if suite not in ref["results"].suites or suite not in by_name[name]["results"].suites:
        continue
      mine = ref["results"].suites[suite]["rate"]
      theirs = by_name[name]["results"].suites[suite]["rate"]
      paper_ref, paper_other = PAPER[reference][i], PAPER[name][i]
      lines.append(f"| {name} | {report.SUITE_TITLES[suite]} | {paper_ref:g} vs {paper_other:g} "
                   f"| {report.rate_cell(mine)} vs {report.rate_cell(theirs)} | "
                   f"{ordering_verdict(mine, theirs, paper_ref, paper_other)} |")
  return "\n".join(lines) + "\n"


def fed_back_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
  """Per row with them, the held-out last-frame token accuracy with the demo's actions fed
  (teacher forcing) and with the network's own fed back (closed loop), in points; "" when no
  row has them (rows measured before they existed)."""
  lines = ["| row | demo's actions fed | own actions fed back | difference (points) |",
           "| --- | ---: | ---: | ---: |"]
  for r in rows:
    held_out = r.get("held_out", {})
    if r.get("same_as") or "fed_back/accuracy" not in held_out:
      continue
    forced, own = held_out["last_frame/accuracy"], held_out["fed_back/accuracy"]
    lines.append(f"| {r['row']} | {100 * forced:.1f}% | {100 * own:.1f}% | "
                 f"{100 * (own - forced):+.1f} |")
  return "\n".join(lines) + "\n" if len(lines) > 2 else ""


def markdown(rows: Sequence[Mapping[str, Any]], header: str) -> str:
  """Table 2's layout: success % [95% CI] (episodes) per suite, held-out token accuracy /
  cross-entropy, inference ms, parameters, train steps and wall time, the paper's numbers."""
  suite_names = [s for s in SUITES if any(s in r["results"].suites for r in rows)]
  lines = [header, "",
           "| Model | " + " | ".join(report.SUITE_TITLES[s] for s in suite_names)
           + " | Held-out demos: token acc. / CE | Inference (ms) | Params | Train steps "
           "| Train wall (s) | Paper (seen/unseen/distr./backgr., ms) |",
           "|" + " --- |" * (len(suite_names) + 7)]
  for r in rows:
    cells = [report.rate_cell(r["results"].suites[s]["rate"]) for s in suite_names]
    name = f"{r['row']} (= {r['same_as']})" if r.get("same_as") else r["row"]
    lines.append(f"| {name} | " + " | ".join(cells)
                 + f" | {tables.token_cell(r.get('held_out', {}))} | {r['latency_ms']:.1f} | "
                 f"{r['params']:,} | {r['steps']} | {r['train_s']:.0f} | "
                 f"{_paper_cell(r['row'])} |")
  note = tables.device_note(rows, tables.device_name())
  orderings = orderings_markdown(rows)
  fed_back = fed_back_markdown(rows)
  return ("\n".join(lines) + "\n" + ("\n" + note if note else "")
          + ("\nHeld-out token accuracy at the windows' last frames, with the demo's actions "
             "fed and with the policy's own fed back (closed loop on the demo's frames):\n\n"
             + fed_back if fed_back else "")
          + ("\nThe paper's orderings (95% Wilson intervals; \"holds\" only where they are "
             "disjoint):\n\n" + orderings if orderings else ""))
