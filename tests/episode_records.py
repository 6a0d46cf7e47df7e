"""Hand-written per-episode evaluation records (the ``EvaluationResults.episodes`` format) and
their summaries, for the tests of the comparison tables and their cache."""

from collections.abc import Sequence

from robotics_transformer.evaluation import core as evaluation


def episode_records(suite: str, successes: Sequence[bool]) -> list[dict]:
  """One ``pick`` episode of level "all" of ``suite`` per entry of ``successes``."""
  return [{"suite": suite, "level": "all", "instruction": "pick apple", "skill": "pick",
           "success": s, "mode": "success" if s else "timeout_no_progress", "length": 5,
           "truncated": False, "task_displacement": 0.0, "other_displacement": 0.0}
          for s in successes]


def summary(agent: str, successes: Sequence[bool], suite: str = "seen"
            ) -> evaluation.EvaluationResults:
  """``evaluation.summarize`` of :func:`episode_records` (step limit 35)."""
  return evaluation.summarize(agent, episode_records(suite, successes), 35)
