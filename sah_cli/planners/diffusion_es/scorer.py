"""Diffusion-ES's scorer (``reference/diffusion_facts.md`` 1.7): SAH's metric set, PDM's aggregation.

The metrics are those of :class:`~sah_cli.planners.pdm.sah_scorer.SAHScorer` (Diffusion-ES's scorer
is the one SAH-Drive forked): no at-fault collision, drivable area, driving direction and the
continuous speed-limit term as multiplicative metrics; progress, TTC (box at max(v, 1.5 m/s)),
comfort, lane following and proximity as weighted metrics, with Diffusion-ES's weights 2 / 5 / 5 /
1 / 5. Unlike SAH-Drive, the weighted average is **multiplied** by the product of the
multiplicative metrics, as in PDM-Closed and Diffusion-ES, so a colliding or off-road candidate
scores 0. Scores are on 0 .. ``scale`` (100): Diffusion-ES's cost is -100 x its PDM score.
"""

from __future__ import annotations

import numpy as np

from sah_cli.geometry import Array
from sah_cli.planners.pdm.config import SAHScorerConfig
from sah_cli.planners.pdm.sah_scorer import SAHScorer
from sah_cli.planners.pdm.scorer import ScoreResult, ScoringContext

#: The multiplicative metrics, by their ScoreResult term names.
MULTIPLICATIVE = ("no_at_fault_collision", "drivable_area", "driving_direction", "speed_limit")


def multiplicative_scores(result: ScoreResult) -> np.ndarray:
    """``[N]`` Diffusion-ES scores of a SAH-scorer result: weighted average x product of the
    multiplicative terms (the SAH result's ``scores`` are the weighted average alone)."""
    product = np.ones(len(result.scores))
    for name in MULTIPLICATIVE:
        product = product * result.terms[name]
    return np.asarray(result.scores, dtype=np.float64) * product


class DiffusionESScorer:
    """Scores simulated candidates ``[N, T, S]`` like Diffusion-ES (module docstring)."""

    name = "diffusion_es"

    def __init__(self, cfg: SAHScorerConfig) -> None:
        self.cfg = cfg
        self._inner = SAHScorer(cfg)

    def score(self, states: Array, ctx: ScoringContext) -> ScoreResult:
        """The scores (0 .. scale) and every term; progress is normalised over this batch."""
        res = self._inner.score(states, ctx)
        terms = dict(res.terms, weighted_average=np.asarray(res.scores))
        return ScoreResult(multiplicative_scores(res), terms, res.collision_step, res.ttc_step)
