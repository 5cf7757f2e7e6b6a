"""Metrics stage, scenario score: nuPlan's weighted-average aggregator and interPlan's per-type one.

score = (product of the multiplier metrics) x (sum of w_i s_i / sum of w_i over the other scored
metrics) (pdm_nuplan_facts.md B.3, interplan_facts.md 2.4). Metrics that were not computed
(NaN) are skipped and their weight dropped, as the devkit does with a None score.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

#: nuPlan's "multiple_metrics" of the closed-loop aggregators.
NUPLAN_MULTIPLIERS: tuple[str, ...] = (
    "no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
    "driving_direction_compliance",
)
#: nuPlan's weights (sum 16).
NUPLAN_WEIGHTS: Mapping[str, float] = {
    "ego_progress_along_expert_route": 5.0, "time_to_collision_within_bound": 5.0,
    "speed_limit_compliance": 4.0, "ego_is_comfortable": 2.0,
}
#: Metrics that are scored in each benchmark (the others are statistics only).
NUPLAN_SCORED: tuple[str, ...] = NUPLAN_MULTIPLIERS + tuple(NUPLAN_WEIGHTS)
INTERPLAN_SCORED: tuple[str, ...] = NUPLAN_SCORED + ("lane_changes_to_goal", "ego_sorts_obstacle")

#: interPlan's weights; anything else scored gets DEFAULT_WEIGHT (sum 20, or 21 with driving direction).
INTERPLAN_WEIGHTS: Mapping[str, float] = {**NUPLAN_WEIGHTS, "lane_changes_to_goal": 4.0}
DEFAULT_WEIGHT = 1.0

#: Our long-tail types -> interPlan's multiplier groups: construction_zone is interPlan's
#: approaching_construction_zone; accident_zone, nudge, overtake use ego_sorts_stopped_vehicle
#: (driving direction is then weighted, not a multiplier); jaywalker keeps all four nuPlan
#: multipliers plus ego_sorts_jaywalking_pedestrian; the density (lane-change) types and anything
#: else use nuPlan's four.
_SORTS_INSTEAD_OF_DIRECTION = frozenset({"construction_zone", "accident_zone", "nudge", "overtake"})
_SORTS_AND_DIRECTION = frozenset({"jaywalker"})


def interplan_multipliers(scenario_type: str) -> tuple[str, ...]:
    """interPlan's multiplier metrics for a scenario type."""
    if scenario_type in _SORTS_INSTEAD_OF_DIRECTION:
        return ("no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_making_progress",
                "ego_sorts_obstacle")
    if scenario_type in _SORTS_AND_DIRECTION:
        return NUPLAN_MULTIPLIERS + ("ego_sorts_obstacle",)
    return NUPLAN_MULTIPLIERS


def uses_ego_sorts(scenario_type: str) -> bool:
    """Whether interPlan scores ``ego_sorts_obstacle`` for this type."""
    return "ego_sorts_obstacle" in interplan_multipliers(scenario_type)


def weighted_score(scores: Mapping[str, float], multipliers: tuple[str, ...], weights: Mapping[str, float],
                   scored: tuple[str, ...], default_weight: float = DEFAULT_WEIGHT) -> float:
    """Product of the multipliers times the weighted mean of the other scored metrics.

    Args:
        scores: metric name -> score in [0, 1] (NaN: not computed, skipped).
        multipliers: names multiplied in.
        weights: weights of the averaged metrics (others get ``default_weight``).
        scored: every metric name that takes part.
    """
    prod = 1.0
    num = den = 0.0
    for name in scored:
        s = scores.get(name, math.nan)
        if s is None or math.isnan(s):
            continue
        if name in multipliers:
            prod *= s
        else:
            w = weights.get(name, default_weight)
            num += w * s
            den += w
    return prod * (num / den if den > 0 else 1.0)


def nuplan_score(scores: Mapping[str, float]) -> float:
    """nuPlan's closed-loop scenario score (CLS), in [0, 1]."""
    return weighted_score(scores, NUPLAN_MULTIPLIERS, NUPLAN_WEIGHTS, NUPLAN_SCORED)


def interplan_score(scores: Mapping[str, float], scenario_type: str) -> float:
    """interPlan's scenario score for a scenario type, in [0, 1] (``ego_sorts_obstacle`` only takes
    part for the types that have it as a multiplier)."""
    mult = interplan_multipliers(scenario_type)
    scored = tuple(m for m in INTERPLAN_SCORED if m != "ego_sorts_obstacle" or m in mult)
    return weighted_score(scores, mult, INTERPLAN_WEIGHTS, scored)
