"""Instruction-level hold-out: instructions that must never reach a training batch.

Matching is on normalised text (lower case, surrounding whitespace stripped, inner runs of
whitespace collapsed to one space). An episode is held out when ANY of its steps' instructions
matches. :data:`PAPER_UNSEEN_INSTRUCTIONS` is the paper's list of 53 unseen instructions
(Appendix, "List of Unseen Instructions"), excluded from its training data.
"""

from __future__ import annotations

from collections.abc import Iterable

PAPER_UNSEEN_INSTRUCTIONS: tuple[str, ...] = (
    "pick coke can from top drawer and place on counter",
    "pick green can from top drawer and place on counter",
    "pick green rice chip bag from middle drawer and place on counter",
    "pick redbull can from top drawer and place on counter",
    "place 7up can into bottom drawer",
    "place brown chip bag into top drawer",
    "place green can into middle drawer",
    "move 7up can near redbull can",
    "move apple near green rice chip bag",
    "move apple near paper bowl",
    "move apple near redbull can",
    "move blue chip bag near blue plastic bottle",
    "move blue chip bag near pepsi can",
    "move blue chip bag near sponge",
    "move brown chip bag near apple",
    "move brown chip bag near green rice chip bag",
    "move brown chip bag near redbull can",
    "move coke can near green jalapeno chip bag",
    "move coke can near water bottle",
    "move green can near 7up can",
    "move green can near apple",
    "move green can near coke can",
    "move green jalapeno chip bag near blue chip bag",
    "move green rice chip bag near orange",
    "move green rice chip bag near orange can",
    "move green rice chip bag near paper bowl",
    "move orange can near brown chip bag",
    "move pepsi can near orange can",
    "move redbull can near coke can",
    "move rxbar blueberry near blue plastic bottle",
    "move rxbar blueberry near orange can",
    "move rxbar chocolate near paper bowl",
    "move rxbar chocolate near rxbar blueberry",
    "move sponge near apple",
    "move water bottle near 7up can",
    "move water bottle near sponge",
    "move white bowl near orange can",
    "pick blue plastic bottle",
    "pick green rice chip bag",
    "pick orange",
    "pick rxbar chocolate",
    "pick sponge",
    "place pepsi can upright",
    "knock orange can over",
    "pick blue plastic bottle from paper bowl and place on counter",
    "pick brown chip bag from white bowl and place on counter",
    "pick green can from paper bowl and place on counter",
    "pick green jalapeno chip bag from white bowl and place on counter",
    "pick orange can from white bowl and place on counter",
    "pick redbull can from white bowl and place on counter",
    "place blue plastic bottle into paper bowl",
    "place coke can into paper bowl",
    "place orange can into paper bowl",
)


def normalize_instruction(text: str | bytes) -> str:
  """Lower case, stripped, single-spaced form used for hold-out matching."""
  if isinstance(text, bytes):
    text = text.decode("utf-8")
  return " ".join(text.lower().split())


class InstructionHoldOut:
  """A set of held-out instructions; :meth:`holds_out` tells whether an episode is excluded."""

  def __init__(self, instructions: Iterable[str | bytes] = ()):
    self.instructions = frozenset(normalize_instruction(s) for s in instructions)

  def __len__(self) -> int:
    return len(self.instructions)

  def holds_out(self, episode_instructions: Iterable[str | bytes]) -> bool:
    """True when any of the episode's (per-step) instructions is held out."""
    return bool(self.instructions) and any(
        normalize_instruction(s) in self.instructions for s in set(episode_instructions))


def with_paper_unseen(instructions: Iterable[str | bytes]) -> tuple[str, ...]:
  """``instructions`` (normalised, order kept) plus every :data:`PAPER_UNSEEN_INSTRUCTIONS`
  not among them: the hold-out of training on this project's classroom demos."""
  out = list(dict.fromkeys(normalize_instruction(s) for s in instructions))
  out += [s for s in PAPER_UNSEEN_INSTRUCTIONS if s not in set(out)]
  return tuple(out)


def unseen_leaks(held_out_instructions: Iterable[str | bytes],
                 evaluated_instructions: Iterable[str | bytes]) -> list[str]:
  """Sorted evaluated instructions that are paper-unseen but not held out of training: an
  "unseen" score on them would measure instructions the policy may have trained on."""
  held = InstructionHoldOut(held_out_instructions).instructions
  unseen = frozenset(PAPER_UNSEEN_INSTRUCTIONS)
  return sorted({normalize_instruction(s) for s in evaluated_instructions}
                & unseen - held)


def check_unseen_held_out(held_out_instructions: Iterable[str | bytes],
                          evaluated_instructions: Iterable[str | bytes], what: str) -> None:
  """Raises ValueError naming the :func:`unseen_leaks` of an evaluation (``what`` says which)."""
  leaks = unseen_leaks(held_out_instructions, evaluated_instructions)
  if leaks:
    raise ValueError(
        f"{what}: {len(leaks)} evaluated unseen instruction(s) are not held out of the "
        f"training data (data.held_out_instructions), e.g. {leaks[:3]}; hold them out "
        "(data.config.with_classroom_holdout) or evaluate on other instructions")
