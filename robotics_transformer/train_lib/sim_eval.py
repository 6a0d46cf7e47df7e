"""The real-to-sim model-selection hook: an evaluator the training loop calls every
``config.sim_eval.every_steps`` steps (and at the end) with the current policy variables.

The loop only knows :data:`SimEvaluator`; :func:`make_sim_evaluator` builds the real one on
the evaluation package (``evaluation.core.evaluate_policy`` with a
``sequence_agent.sequence_policy.SequencePolicy``): a fixed task set (``sim_eval.suite``,
``sim_eval.episodes`` episodes drawn once from ``sim_eval.seed``) in one simulator built at the
model's image size, so every evaluation of a run sees the same episodes. Tests pass a fake.
In a multi-process run each process simulates its share of the world batches
(``evaluate_policy(shard=...)``) and every process gets the joined result (the same
``sim_success`` everywhere); process 0 writes the videos (of its own episodes).

The episodes are the *selection* stream (``evaluation.core.PURPOSES``): ``python -m
robotics_transformer.evaluate --seed=S`` with the same seed reports on other episodes, so a
"best" checkpoint is never scored on the episodes it was selected on.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping
from typing import Any

import ml_collections

from robotics_transformer.data import holdout


@dataclasses.dataclass(frozen=True)
class SimEvalResult:
  """Success of a policy in the simulator.

  Attributes:
    success: skill -> success rate in [0, 1].
    episodes: skill -> number of episodes behind the rate.
    video_path: a rollout video written by the evaluator, if any.
  """
  success: Mapping[str, float]
  episodes: Mapping[str, int]
  video_path: str | None = None

  @property
  def overall(self) -> float:
    """Success over all episodes (skills weighted by their episode counts)."""
    total = sum(self.episodes.values())
    if not total:
      return float("nan")
    return sum(self.success[s] * self.episodes[s] for s in self.success) / total


SELECTION = "selection"   # the evaluation purpose of model selection (evaluation.core)

# (policy variables {"params", "batch_stats"}, training step) -> result.
SimEvaluator = Callable[[Mapping[str, Any], int], SimEvalResult]


def result_scalars(result: SimEvalResult) -> dict[str, float]:
  """``{"success": overall, "success/<skill>": rate}`` for the metric writers."""
  out = {"success": result.overall}
  out.update({f"success/{skill}": rate for skill, rate in sorted(result.success.items())})
  return out


def format_table(result: SimEvalResult) -> str:
  """A plain-text table: skill, episodes, success."""
  rows = [("skill", "episodes", "success")]
  rows += [(s, str(result.episodes[s]), f"{100 * result.success[s]:.1f}%")
           for s in sorted(result.success)]
  rows.append(("all", str(sum(result.episodes.values())), f"{100 * result.overall:.1f}%"))
  widths = [max(len(r[i]) for r in rows) for i in range(3)]
  lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
  lines.insert(1, "  ".join("-" * w for w in widths))
  return "\n".join(lines)


def per_skill_counts(suites: Mapping[str, Any]) -> dict[str, tuple[int, int]]:
  """skill -> (successes, episodes) summed over the suites and levels of an
  ``EvaluationResults.suites`` mapping."""
  counts: dict[str, list[int]] = {}
  for suite in suites.values():
    for level in suite["levels"].values():
      for skill, rate in level["skills"].items():
        c = counts.setdefault(skill, [0, 0])
        c[0] += rate.successes
        c[1] += rate.episodes
  return {skill: (s, n) for skill, (s, n) in counts.items()}


def make_sim_evaluator(config: ml_collections.ConfigDict, out_dir: str) -> SimEvaluator:
  """The simulated evaluation for ``config`` (module docstring); videos go to ``out_dir``."""
  # Imported here: the simulator (MuJoCo Warp) is only needed when evaluating.
  import jax  # pylint: disable=g-import-not-at-top
  from robotics_transformer import multihost  # pylint: disable=g-import-not-at-top
  from robotics_transformer.evaluation import agents, core, report  # pylint: disable=g-import-not-at-top
  from robotics_transformer.sequence_agent.sequence_policy import SequencePolicy  # pylint: disable=g-import-not-at-top

  sim = config.sim_eval
  key = jax.random.key(sim.seed)
  image_size = (int(config.model.image_height), int(config.model.image_width))
  plan = core.plan_episodes(sim.suite, sim.episodes, key, purpose=SELECTION)
  # Selecting on "unseen" instructions the training batches may contain would select for
  # memorisation: refuse unless the pipeline holds them out.
  holdout.check_unseen_held_out(config.data.held_out_instructions,
                                [task.instruction for _, _, task in plan],
                                f"sim_eval.suite={sim.suite!r}")
  env = core.make_env([task for _, _, task in plan], sim.num_worlds, image_size,
                      sim.encoder, os.path.expanduser(sim.embedding_cache) or None)

  made: list[agents.Agent] = []  # the first evaluation's agent

  def evaluate(variables: Mapping[str, Any], step: int) -> SimEvalResult:
    policy = SequencePolicy(config, variables)
    # Every evaluation drives the first one's agent functions with its own variables, so
    # evaluate_policy reuses the compiled rollout instead of compiling it at every step.
    if not made:
      made.append(agents.policy_agent(policy, image_size))
    agent = dataclasses.replace(made[0], params=policy.variables)
    shard = (jax.process_index(), jax.process_count())
    results = core.evaluate_policy(agent, sim.suite, sim.episodes, key, env=env,
                                   max_steps=sim.max_steps or None, videos=sim.video,
                                   progress=False, purpose=SELECTION, shard=shard)
    if shard[1] > 1:  # each process ran its share of the world batches: join them
      results = core.merge_shards(results.agent, multihost.allgather_json(results.episodes),
                                  env.num_worlds, results.max_steps, results.videos)
    counts = per_skill_counts(results.suites)
    video = None
    if sim.video and results.videos and jax.process_index() == 0:
      paths = report.write_videos(os.path.join(out_dir, f"step_{step}"), results)
      video = paths[0] if paths else None
    return SimEvalResult(success={s: k / n for s, (k, n) in counts.items()},
                         episodes={s: n for s, (_, n) in counts.items()}, video_path=video)

  return evaluate
