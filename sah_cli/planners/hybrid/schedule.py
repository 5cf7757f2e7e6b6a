"""SAH-Drive's frame schedule (``reference/sah_drive_facts.md`` 1.9): which steps run at an iteration."""

from __future__ import annotations

from dataclasses import dataclass

from sah_cli.planners.hybrid.config import ScheduleConfig
from sah_cli.planners.hybrid.neuron import RULE


@dataclass(frozen=True)
class Steps:
    """What one planner call does: ``replan`` (False: the previous trajectory is returned unchanged),
    ``rule`` (the PDM step), ``learning`` (diffusion sampling, joint scoring, fusion, decision)."""

    replan: bool
    rule: bool
    learning: bool


def steps_at(iteration: int, label: str, diffusion_every: int, cfg: ScheduleConfig) -> Steps:
    """The steps of ``iteration`` given the current label and learning period.

    Replan every ``replan_every`` iterations; the learning step at multiples of ``diffusion_every``
    (within replans); the rule step at every replan while the label is rule, and with every learning
    step (the decision needs both scores).
    """
    if iteration % cfg.replan_every != 0:
        return Steps(False, False, False)
    learning = iteration % diffusion_every == 0
    return Steps(True, label == RULE or learning, learning)
