"""Heterogeneous data (paper Sec. 6.3, Table 4) in the simulator: the two data domains, the
models trained on them and the table they fill (``benchmarks/heterogeneous_data.py`` runs them).

Domains (the paper: Classroom = Everyday Robots demos; Kuka = QT-Opt bin-picking, another
robot, other objects, other scenes, other action conventions):

- A, "classroom": the ``pick`` skill on the six cans, original background, actions stored as
  the RT-1 dict (data adapter ``fractal``).
- B, "kuka-convention kitchen": ``pick`` on the six other pickable objects (bottle, apple, chip
  bags, rxbar) in the "new kitchen" background (counter, cabinets, wall, floor and lighting
  changed), actions stored in the Kuka convention (gripper as a close command in [0, 1];
  ``sim.collect(action_convention="kuka")``) and read back through the paper's Kuka mapping
  (data adapter ``sim_kuka``: roll/pitch -> 0, ``2 clip(c, 0, 1) - 1``; only successful
  episodes). The pick expert never rolls or pitches the wrist, so the round trip gives the
  expert's actions back up to the float32 rounding of ``g + 1`` in the gripper (<= 2**-24;
  tested in ``tests/test_adapters.py`` and ``tests/test_sim_collect.py``).

Models (same model row, steps, batch and seed; ``row_training``): ``a_only`` trained on A's
demos; ``a_plus_b`` on A + B, sampling weights 2 : 1 (66/34 of the batch slots in expectation,
the fractal : Kuka ratio ``data/config.py`` documents for the paper's run). Both are scored on
A's tasks in A's visuals and on B's tasks in B's visuals (:func:`eval_plan`), and on each
domain's held-out demos (``train[95%:]``; :func:`held_out_metrics`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

from robotics_transformer.data import config as data_config
from robotics_transformer.evaluation import report
from robotics_transformer.experiments import row_runner, row_training, tables
from robotics_transformer.sim import collect, suites
from robotics_transformer.sim.backgrounds import Background
from robotics_transformer.sim.tasks import Task

MODEL_ROW = "rt1"
# The paper's Table 4: (Classroom eval, Bin-picking eval) success %.
PAPER_TABLE4 = {"a_only": (92, 22), "a_plus_b": (90, 39)}
PAPER_DATA = {"a_only": "Classroom", "a_plus_b": "Classroom + Kuka"}


@dataclasses.dataclass(frozen=True)
class Domain:
  """One data domain: its tasks, visuals and the action convention its demos are stored in.

  Attributes:
    key: "a" or "b" (the demo folder is ``<out>/demos_<key>``).
    label: dataset label in the training mixture.
    title: column title of its evaluation.
    objects: the pickable objects of its ``pick`` tasks.
    background: the background level its demos and evaluation render with.
    action_convention: ``sim.collect.ACTION_CONVENTIONS`` key of its stored actions.
    adapter: the data adapter that reads its demos back into RT-1 actions.
    weight: its sampling weight when mixed.
    seed_offset: added to the seed of its collection (the two domains draw other scenes).
  """
  key: str
  label: str
  title: str
  objects: tuple[str, ...]
  background: Background
  action_convention: str
  adapter: str
  weight: float
  seed_offset: int

  def tasks(self) -> list[Task]:
    """Its ``pick`` tasks under the training randomisation (0-4 distractors)."""
    picks = {t.object: t for t in suites.parse_tasks("pick")}
    missing = [o for o in self.objects if o not in picks]
    if missing:
      raise ValueError(f"domain {self.key}: objects {missing} have no seen pick task; "
                       f"expected some of {sorted(picks)}")
    return [picks[o].with_variation(background=self.background) for o in self.objects]


DOMAINS = {
    "a": Domain("a", "classroom", "Classroom eval (domain A)",
                ("coke can", "pepsi can", "7up can", "redbull can", "green can", "orange can"),
                Background.ORIGINAL, "rt1", "fractal", weight=2.0, seed_offset=0),
    "b": Domain("b", "kitchen_kuka", "Kuka-convention kitchen eval (domain B)",
                ("water bottle", "apple", "brown chip bag", "blue chip bag",
                 "green jalapeno chip bag", "rxbar blueberry"),
                Background.NEW_KITCHEN, "kuka", "sim_kuka", weight=1.0, seed_offset=1),
}


@dataclasses.dataclass(frozen=True)
class Model:
  """A trained row: its workdir name, the "Training data" cell and its domains."""
  name: str
  data: str
  domains: tuple[str, ...]


MODELS = (
    Model("a_only", "Classroom (A) only", ("a",)),
    Model("a_plus_b", "Classroom (A) + Kuka-convention kitchen (B), weights 2 : 1 (66/34)",
          ("a", "b")),
)


def check_disjoint(domains: Mapping[str, Domain]) -> None:
  """Raises if two domains share an instruction (their task sets must differ)."""
  seen: dict[str, str] = {}
  for domain in domains.values():
    for task in domain.tasks():
      if task.instruction in seen:
        raise ValueError(f"instruction {task.instruction!r} is in domains {seen[task.instruction]}"
                         f" and {domain.key}; expected disjoint task sets")
      seen[task.instruction] = domain.key


def collect_domain(domain: Domain, out: str, scale: row_training.Scale, demos: int, seed: int,
                   progress: bool) -> collect.CollectResult:
  """Scripted-expert demos of ``domain`` in ``<out>/demos_<key>`` (resumes a collection)."""
  return row_training.collect_scale_demos(
      os.path.join(out, f"demos_{domain.key}"), domain.tasks(), demos, scale,
      seed=seed + domain.seed_offset, progress=progress, name=f"{domain.label}_demos",
      action_convention=domain.action_convention)


def mixture(model: Model, dataset_dirs: Mapping[str, str]) -> dict:
  """label -> ``dataset_config`` of the model's domains (the domains' adapters and weights)."""
  missing = [d for d in model.domains if d not in dataset_dirs]
  if missing:
    raise KeyError(f"model {model.name}: no demos for domains {missing}; collected: "
                   f"{sorted(dataset_dirs)}")
  return {DOMAINS[d].label: data_config.dataset_config(
      dataset_dirs[d], adapter=DOMAINS[d].adapter, weight=DOMAINS[d].weight)
          for d in model.domains}


def eval_plan() -> dict[str, dict[str, list[Task]]]:
  """Evaluation "suites": ``domain_a`` / ``domain_b`` -> one level of the domain's tasks."""
  return {f"domain_{d.key}": {"all": d.tasks()} for d in DOMAINS.values()}


def row_spec(model: Model, out: str, scale: row_training.Scale,
             dataset_dirs: Mapping[str, str], **training) -> row_runner.RowSpec:
  """``model``'s row: ``MODEL_ROW`` on its mixture at ``scale`` (``training``: the overrides of
  ``row_training.training_config``), with its training-data cells and mixture."""
  config = row_training.training_config(MODEL_ROW, scale, mixture(model, dataset_dirs),
                                        **training)
  return row_runner.RowSpec(
      model.name, config, row_runner.row_workdir(out, model.name),
      fields={"data": model.data, "base": scale.base,
              "mixture": {DOMAINS[d].label: {"weight": DOMAINS[d].weight,
                                              "adapter": DOMAINS[d].adapter,
                                              "dataset": dataset_dirs[d]}
                          for d in model.domains}})


def held_out_metrics(dataset_dirs: Mapping[str, str]) -> row_runner.HeldOutFn:
  """(policy, config) -> domain key -> ``row_training.offline_metrics`` on that domain's
  held-out demos (every model is scored on both domains)."""
  def metrics(policy, config) -> dict[str, dict[str, float]]:
    return {d: row_training.offline_metrics(policy, config, {
        DOMAINS[d].label: data_config.dataset_config(dataset_dirs[d],
                                                     adapter=DOMAINS[d].adapter)})
            for d in sorted(dataset_dirs)}
  return metrics


def table_metadata(demos: Mapping[str, collect.CollectResult], collect_s: float
                   ) -> dict[str, Any]:
  """The JSON's table-level entries: collection time, the paper's Table 4 and the domains."""
  return {"collect_s": collect_s, "paper_table4": PAPER_TABLE4,
          "domains": {d.key: {**dataclasses.asdict(d), "background": d.background.label,
                              "tasks": [t.instruction for t in d.tasks()],
                              "episodes_written": demos[d.key].episodes_written}
                      for d in DOMAINS.values()}}


def markdown(rows: Sequence[Mapping[str, Any]], header: str) -> str:
  """Table 4's layout (Models, Training data, Domain A eval, Domain B eval), the paper's
  numbers, then our held-out-demo token accuracy per domain."""
  a, b = DOMAINS["a"], DOMAINS["b"]
  lines = [header, "",
           f"| Models | Training data | {a.title} | {b.title} | Paper (Table 4): training "
           "data, Classroom eval, Bin-picking eval | Held-out demos of A; of B: action-token "
           "accuracy %, cross-entropy (nats/token) (not in the paper) |",
           "| --- | --- | --- | --- | --- | --- |"]
  for r in rows:
    res = r["results"].suites
    paper = PAPER_TABLE4[r["row"]]
    lines.append(f"| RT-1 ({r['base']}) | {r['data']} | "
                 f"{report.rate_cell(res['domain_a']['rate'])} | "
                 f"{report.rate_cell(res['domain_b']['rate'])} | "
                 f"RT-1, {PAPER_DATA[r['row']]}: {paper[0]}% / {paper[1]}% | "
                 + "; ".join(tables.token_cell(r["held_out"][d], ", ") for d in ("a", "b"))
                 + " |")
  lines += ["", "Success % [95% Wilson CI] (episodes). Failure modes (episodes):", "",
            report.failure_table([r["results"] for r in rows])]
  return "\n".join(lines) + "\n"
