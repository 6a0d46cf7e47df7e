"""Heterogeneous data (paper Sec. 6.3, Table 4) in the simulator: does adding a second
domain's demos, stored in another robot's action convention, improve that domain's tasks
without hurting the first?

::

    python benchmarks/heterogeneous_data.py --out=/tmp/hetero
    python benchmarks/heterogeneous_data.py --out=/tmp/hetero --demos=48 --steps=300 \\
        --episodes=8 --progress

Domains and models: ``experiments/heterogeneous_data.py`` (A: ``pick`` on the six cans, the
original background, actions in the RT-1 convention; B: ``pick`` on six other objects in the
"new kitchen" background, actions stored in the Kuka convention and read back through the
paper's Kuka mapping). ``a_only`` trains on A's demos, ``a_plus_b`` on A + B with sampling
weights 2 : 1 (same model row, steps, batch and seed).

Both are evaluated on A's tasks rendered in A's visuals and on B's tasks in B's visuals
(``evaluation.evaluate_policy``: success % with a 95% Wilson interval), and, as a finer
signal than success at small budgets (not in the paper), by their action-token accuracy on
each domain's held-out demos (the ``train[95%:]`` split, ``row_training.offline_metrics``);
written as ``<out>/heterogeneous_data.md`` (Table 4's layout, the paper's numbers beside) and
``heterogeneous_data.json`` (``experiments.row_runner.run_rows``). Resumable: collections and
training runs finished in ``<out>`` are skipped on a re-run, and a model in the JSON with the
same training config and evaluation settings is not evaluated again (models there that a run
does not ask for stay in it). A model that fails is listed under the table, the other still
runs, and the exit status is 1.
"""

from __future__ import annotations

import os
import sys
import time

from absl import flags

from robotics_transformer import cli
from robotics_transformer.experiments import heterogeneous_data as hetero
from robotics_transformer.experiments import row_runner, row_training, tables
from robotics_transformer.train_lib import config_checks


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
  flags.DEFINE_list("models", [m.name for m in hetero.MODELS], "Models to train.",
                    flag_values=fv)
  flags.DEFINE_bool("progress", False, "Progress bars.", flag_values=fv)
  cli.require_choices("models", [m.name for m in hetero.MODELS], fv)


def parse_args(argv=None) -> flags.FlagValues:
  """The flags of ``argv`` (the arguments after the program name; None: ``sys.argv[1:]``)."""
  return cli.parse_flags(define_flags, argv, __doc__)


def main(argv=None) -> int:
  args = parse_args(argv)
  scale = row_training.SCALES[args.scale]
  hetero.check_disjoint(hetero.DOMAINS)
  models = [m for m in hetero.MODELS if m.name in args.models]
  training = dict(steps=args.steps, batch_size=args.batch_size, seed=args.seed)
  try:  # every model's config, before the collection, not after
    row_runner.check_row_configs(
        [hetero.row_spec(m, args.out, scale, {d: os.path.join(args.out, f"demos_{d}")
                                              for d in hetero.DOMAINS}, **training)
         for m in models])
  except config_checks.ConfigError as e:
    cli.usage_error(str(e))
  os.makedirs(args.out, exist_ok=True)
  start = time.perf_counter()
  # Every model is scored on both domains' held-out demos: both are collected.
  demos = {d: hetero.collect_domain(hetero.DOMAINS[d], args.out, scale,
                                    args.demos or scale.demos, args.seed, args.progress)
           for d in sorted(hetero.DOMAINS)}
  collect_s = time.perf_counter() - start
  dirs = {d: r.dataset_dir for d, r in demos.items()}
  specs = [hetero.row_spec(m, args.out, scale, dirs, **training) for m in models]
  evaluation = row_runner.Evaluation(
      hetero.eval_plan(), args.episodes or scale.episodes, args.seed, scale.num_worlds,
      (scale.height, scale.width), max_steps=args.max_steps or None, share_env=True,
      embedding_cache=os.path.join(args.out, "eval_embeddings.json"))
  header = tables.run_header(
      "heterogeneous_data", f"{args.scale} ({scale.base}, {scale.height} x {scale.width})",
      "demos per domain " + ", ".join(f"{d}: {r.episodes_written}" for d, r in demos.items()))
  writer = tables.TableWriter(args.out, "heterogeneous_data", header, hetero.markdown,
                              metadata=hetero.table_metadata(demos, collect_s))
  _, failed = row_runner.run_rows(specs, evaluation, writer,
                                  held_out=hetero.held_out_metrics(dirs),
                                  keyed_on_evaluation=True, progress=args.progress)
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
