"""Heterogeneous data (paper Sec. 6.3, Table 4) in the simulator: does adding a second
domain's demos, stored in another robot's action convention, improve that domain's tasks
without hurting the first?

::

    python benchmarks/heterogeneous_data.py --out=/tmp/hetero
    python benchmarks/heterogeneous_data.py --out=/tmp/hetero --demos=48 --steps=300 \\
        --episodes=8 --progress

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

Models (same model row, steps, batch and seed; ``experiments.row_training``):

- ``a_only``: trained on A's demos;
- ``a_plus_b``: trained on A + B, sampling weights 2 : 1 (66/34 of the batch slots in
  expectation, the fractal : Kuka ratio ``data/config.py`` documents for the paper's run).

Both are evaluated on A's tasks rendered in A's visuals and on B's tasks in B's visuals
(``evaluation.evaluate_policy``: success % with a 95% Wilson interval), and, as a finer
signal than success at small budgets (not in the paper), by their action-token accuracy on
each domain's held-out demos (the ``train[95%:]`` split, ``row_training.offline_metrics``);
written as
``<out>/heterogeneous_data.md`` (Table 4's layout, the paper's numbers beside) and
``heterogeneous_data.json``. Resumable: collections, training runs and evaluations that are
finished in ``<out>`` are skipped on a re-run with the same arguments.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time

import jax
from absl import flags

from robotics_transformer import cli
from robotics_transformer.data import config as data_config
from robotics_transformer.evaluation import core as evaluation
from robotics_transformer.evaluation import report
from robotics_transformer.experiments import row_training
from robotics_transformer.sim import collect, suites
from robotics_transformer.sim.backgrounds import Background
from robotics_transformer.sim.tasks import Skill, Task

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
    seed_offset: added to ``--seed`` for its collection (the two domains draw other scenes).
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


def check_disjoint(domains: dict[str, Domain]) -> None:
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
  return collect.collect_demos(
      os.path.join(out, f"demos_{domain.key}"), domain.tasks(), demos,
      num_worlds=scale.collect_worlds or scale.num_worlds, height=scale.height,
      width=scale.width, seed=seed + domain.seed_offset, name=f"{domain.label}_demos",
      action_convention=domain.action_convention, labels=scale.labels,
      schedule=scale.schedule, progress=progress)


def mixture(model: Model, dataset_dirs: dict[str, str]) -> dict:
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


def eval_key(episodes: int, seed: int, max_steps: int | None) -> dict:
  """What a cached evaluation must match to be reused (``evaluate_cached``): the episodes per
  level, the seed, the step cap and every task of :func:`eval_plan` (by ``repr``)."""
  return {"episodes": episodes, "seed": seed, "max_steps": max_steps,
          "plan": {s: [repr(t) for t in lv["all"]] for s, lv in eval_plan().items()}}


def evaluate_cached(name: str, workdir: str, policy, env_fn, episodes: int, seed: int,
                    max_steps: int | None, progress: bool) -> evaluation.EvaluationResults:
  """``evaluate_policy`` on :func:`eval_plan`, reusing ``<workdir>/eval.json`` when it holds
  the same episodes, seed, step cap and plan."""
  path = os.path.join(workdir, "eval.json")
  key = eval_key(episodes, seed, max_steps)
  if os.path.exists(path):
    with open(path) as f:
      saved = json.load(f)
    if saved.get("key") == key:
      r = saved["result"]
      return evaluation.summarize(name, r["episodes"], r["max_steps"])
  results = evaluation.evaluate_policy(policy, eval_plan(), episodes=episodes, rng=seed,
                                       env=env_fn(), max_steps=max_steps, progress=progress)
  results.agent = name
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    json.dump({"key": key, "result": results.to_dict()}, f)
  os.replace(tmp, path)
  return results


def offline_cached(workdir: str, trained: row_training.TrainedModel, dirs: dict[str, str]
                   ) -> dict[str, dict[str, float]]:
  """Domain key -> ``row_training.offline_metrics`` on that domain's held-out demos, reusing
  ``<workdir>/offline.json`` when it holds the same checkpoint step and demo folders."""
  path = os.path.join(workdir, "offline.json")
  key = {"steps": trained.steps, "dirs": dirs}
  if os.path.exists(path):
    with open(path) as f:
      saved = json.load(f)
    if saved.get("key") == key:
      return saved["metrics"]
  metrics = {d: row_training.offline_metrics(trained.policy, trained.config, {
      DOMAINS[d].label: data_config.dataset_config(dirs[d], adapter=DOMAINS[d].adapter)})
             for d in sorted(dirs)}
  with open(path, "w") as f:
    json.dump({"key": key, "metrics": metrics}, f)
  return metrics


def _offline_cell(metrics: dict[str, float]) -> str:
  cross_entropy = metrics.get("cross_entropy")
  return (f"{100 * metrics['accuracy']:.1f}%, "
          + ("-" if cross_entropy is None else f"{cross_entropy:.2f}"))


def markdown(rows: list[dict], header: str) -> str:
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
    paper = PAPER_TABLE4[r["model"]]
    lines.append(f"| RT-1 ({r['base']}) | {r['data']} | "
                 f"{report.rate_cell(res['domain_a']['rate'])} | "
                 f"{report.rate_cell(res['domain_b']['rate'])} | "
                 f"RT-1, {PAPER_DATA[r['model']]}: {paper[0]}% / {paper[1]}% | "
                 + "; ".join(_offline_cell(r["offline"][d]) for d in ("a", "b")) + " |")
  lines += ["", "Success % [95% Wilson CI] (episodes). Failure modes (episodes):", "",
            report.failure_table([r["results"] for r in rows])]
  return "\n".join(lines) + "\n"


def _train_wall(workdir: str, trained: row_training.TrainedModel) -> float:
  """The wall time of the call that trained the run (kept in ``train_wall.json``), not of a
  later resume that only loaded it."""
  path = os.path.join(workdir, "train_wall.json")
  if os.path.exists(path):
    with open(path) as f:
      saved = json.load(f)
    if saved.get("steps") == trained.steps:
      return float(saved["train_s"])
  with open(path, "w") as f:
    json.dump({"steps": trained.steps, "train_s": trained.train_s}, f)
  return trained.train_s


def define_flags(fv: flags.FlagValues) -> None:
  flags.DEFINE_string("out", None, "Output folder (demos, runs, tables).", required=True,
                      flag_values=fv)
  flags.DEFINE_enum("scale", "cpu", sorted(row_training.SCALES), "Model size, images and "
                    "budgets.", flag_values=fv)
  flags.DEFINE_integer("steps", 0, "Training steps (0: the scale's).", lower_bound=0,
                       flag_values=fv)
  flags.DEFINE_integer("batch_size", 0, "0: the scale's.", lower_bound=0, flag_values=fv)
  flags.DEFINE_integer("demos", 0, "Demos per domain (0: the scale's).", lower_bound=0,
                       flag_values=fv)
  flags.DEFINE_integer("episodes", 0, "Evaluation episodes per domain (0: the scale's).",
                       lower_bound=0, flag_values=fv)
  flags.DEFINE_integer("max_steps", 0, "Cap on control steps per evaluation episode (0: the "
                       "task's limit).", lower_bound=0, flag_values=fv)
  cli.define_seed(0, "Demo collection, training and evaluation seed.", fv)
  flags.DEFINE_list("models", [m.name for m in MODELS], "Models to train.", flag_values=fv)
  flags.DEFINE_bool("progress", False, "Progress bars.", flag_values=fv)
  cli.require_choices("models", [m.name for m in MODELS], fv)


def parse_args(argv=None) -> flags.FlagValues:
  """The flags of ``argv`` (the arguments after the program name; None: ``sys.argv[1:]``)."""
  return cli.parse_flags(define_flags, argv, __doc__)


def main(argv=None) -> int:
  args = parse_args(argv)
  scale = row_training.SCALES[args.scale]
  check_disjoint(DOMAINS)
  os.makedirs(args.out, exist_ok=True)
  models = [m for m in MODELS if m.name in args.models]
  needed = sorted(DOMAINS)  # every model is scored on both domains' held-out demos
  start = time.perf_counter()
  demos = {d: collect_domain(DOMAINS[d], args.out, scale, args.demos or scale.demos,
                             args.seed, args.progress) for d in needed}
  collect_s = time.perf_counter() - start
  dirs = {d: r.dataset_dir for d, r in demos.items()}
  episodes = args.episodes or scale.episodes
  max_steps = args.max_steps or None
  env = []  # built on first use, shared by both models' evaluations (one compilation)

  def env_fn():
    if not env:
      tasks = [t for lv in eval_plan().values() for t in lv["all"]]
      env.append(evaluation.make_env(tasks, scale.num_worlds, (scale.height, scale.width),
                                     embedding_cache=os.path.join(args.out,
                                                                  "eval_embeddings.json")))
    return env[0]

  header = (f"#### heterogeneous_data: {time.strftime('%Y-%m-%d')}, scale {args.scale} "
            f"({scale.base}, {scale.height} x {scale.width}), {jax.devices()[0].device_kind} x "
            f"{jax.device_count()}, {platform.platform()}; demos per domain "
            + ", ".join(f"{d}: {r.episodes_written}" for d, r in demos.items())
            + f"; `{' '.join(sys.argv)}`")
  rows = []
  for model in models:
    workdir = os.path.join(args.out, model.name)
    config = row_training.training_config(MODEL_ROW, scale, mixture(model, dirs),
                                          steps=args.steps, batch_size=args.batch_size,
                                          seed=args.seed)
    trained = row_training.train_model(config, workdir, progress=args.progress)
    eval_start = time.perf_counter()
    results = evaluate_cached(model.name, workdir, trained.policy, env_fn, episodes, args.seed,
                              max_steps, args.progress)
    offline = offline_cached(workdir, trained, dirs)
    rows.append({"model": model.name, "data": model.data, "base": scale.base,
                 "results": results, "offline": offline, "steps": trained.steps,
                 "train_s": _train_wall(workdir, trained),
                 "eval_s": time.perf_counter() - eval_start,
                 "final_loss": (None if trained.final_loss is None
                                else float(trained.final_loss)),
                 "mixture": {DOMAINS[d].label: {"weight": DOMAINS[d].weight,
                                                 "adapter": DOMAINS[d].adapter,
                                                 "dataset": dirs[d]} for d in model.domains}})
    table = markdown(rows, header)  # rewritten after every model: a partial table survives
    with open(os.path.join(args.out, "heterogeneous_data.md"), "w") as f:
      f.write(table)
    report.write_json(
        os.path.join(args.out, "heterogeneous_data.json"), [r["results"] for r in rows],
        metadata={"collect_s": collect_s, "paper_table4": PAPER_TABLE4,
                  "domains": {d.key: {**dataclasses.asdict(d), "background": d.background.label,
                                      "tasks": [t.instruction for t in d.tasks()],
                                      "episodes_written": demos[d.key].episodes_written}
                              for d in DOMAINS.values()},
                  "models": {r["model"]: {k: v for k, v in r.items() if k != "results"}
                             for r in rows}})
    print(table, flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
