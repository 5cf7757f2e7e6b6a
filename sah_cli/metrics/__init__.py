"""Metrics stage: score one closed-loop run with nuPlan's closed-loop metrics or interPlan's score.

``evaluate(scenario, run, benchmark=...)`` is the single entry point. It computes the shared
per-frame map look-ups once (:mod:`.frames`), calls one pure function per metric (:mod:`.nuplan`,
:mod:`.interplan`) and aggregates (:mod:`.aggregate`). It returns a flat dict with the keys of
:data:`RESULT_KEYS`, in that order. Metrics that do not apply are NaN (interPlan's metrics under
``benchmark="nuplan"``, ``ego_sorts_obstacle`` for types without obstacles).
"""

from __future__ import annotations

import math

from sah_cli.metrics import aggregate, comfort, interplan, nuplan
from sah_cli.metrics.frames import build_index, ego_footprint, ego_frames, path_lookup
from sah_cli.scenario.scenario import Scenario
from sah_cli.sim.types import PACIFICA, SimRun

BENCHMARKS: tuple[str, ...] = ("nuplan", "interplan")

#: Metric scores, under their nuPlan / interPlan names.
METRIC_KEYS: tuple[str, ...] = (
    "no_ego_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "ego_is_making_progress",
    "time_to_collision_within_bound",
    "ego_progress_along_expert_route",
    "speed_limit_compliance",
    "ego_is_comfortable",
    "lane_changes_to_goal",
    "ego_sorts_obstacle",
)
#: Statistics (units in the names): progress ratio and distances, collision counts, the smallest
#: TTC (inf: none within 3 s), the largest overspeed, the worst 1 s backward progress, the lane
#: changes still needed at the end / at the start, the largest outside distance of a corner.
STAT_KEYS: tuple[str, ...] = (
    "ego_progress_ratio",
    "ego_progress_m",
    "expert_progress_m",
    "number_of_at_fault_collisions",
    "number_of_collisions",
    "min_ttc_s",
    "max_overspeed_mps",
    "min_direction_progress_m",
    "max_off_drivable_m",
    "number_of_lane_changes_to_goal",
    "initial_lane_changes_to_goal",
)
#: Every key of :func:`evaluate`'s result, in table-column order; ``score`` is in [0, 1].
RESULT_KEYS: tuple[str, ...] = METRIC_KEYS + STAT_KEYS + ("score",)


def evaluate(scenario: Scenario, run: SimRun, *, benchmark: str) -> dict[str, float]:
    """Score a closed-loop run.

    Args:
        scenario: the scenario that was run (map, expert reference, obstacles, type).
        run: the simulated ego ``[T, S]`` (row 0 = t = 0) and agents on the same steps.
        benchmark: ``"nuplan"`` (CLS) or ``"interplan"`` (adds lane_changes_to_goal and the
            per-type "ego sorts" multiplier).
    Returns:
        ``{key: value}`` for every key of :data:`RESULT_KEYS`.
    """
    if benchmark not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {benchmark!r}; expected one of {', '.join(BENCHMARKS)}")
    nan = math.nan
    # 1. Shared look-ups: the map index, the ego per frame, the expert's path.
    index = build_index(scenario.map)
    frames = ego_frames(index, run.ego, run.dt, PACIFICA)
    expert_center, _ = ego_footprint(scenario.expert_reference, PACIFICA)
    expert = path_lookup(index, expert_center)
    # 2. nuPlan metrics.
    coll = nuplan.no_ego_at_fault_collisions(frames, run.agents)
    ttc = nuplan.time_to_collision_within_bound(frames, run.agents, coll)
    dac = nuplan.drivable_area_compliance(index, frames)
    ddc = nuplan.driving_direction_compliance(scenario.map, frames)
    prog = nuplan.ego_progress_along_expert_route(index, frames.path, expert)
    slc = nuplan.speed_limit_compliance(scenario.map, frames)
    comfortable = comfort.ego_is_comfortable(run.ego, run.dt, PACIFICA)
    out = {
        "no_ego_at_fault_collisions": coll.score,
        "drivable_area_compliance": dac.score,
        "driving_direction_compliance": ddc.score,
        "ego_is_making_progress": nuplan.ego_is_making_progress(prog.ratio),
        "time_to_collision_within_bound": ttc.score,
        "ego_progress_along_expert_route": prog.ratio,
        "speed_limit_compliance": slc.score,
        "ego_is_comfortable": comfortable.score,
        "lane_changes_to_goal": nan,
        "ego_sorts_obstacle": nan,
    }
    stats = {
        "ego_progress_ratio": prog.ratio, "ego_progress_m": prog.ego_m, "expert_progress_m": prog.expert_m,
        "number_of_at_fault_collisions": float(coll.number_at_fault),
        "number_of_collisions": float(coll.number_of_collisions), "min_ttc_s": ttc.min_ttc,
        "max_overspeed_mps": slc.max_overspeed_mps, "min_direction_progress_m": ddc.min_progress_m,
        "max_off_drivable_m": dac.max_distance_m,
        "number_of_lane_changes_to_goal": nan, "initial_lane_changes_to_goal": nan,
    }
    # 3. interPlan metrics and the aggregate.
    if benchmark == "interplan":
        T = run.num_steps
        expert_now = expert if T >= len(expert_center) else path_lookup(index, expert_center[:T])
        lcg = interplan.lane_changes_to_goal(scenario.map, list(frames.route), list(expert_now.route))
        out["lane_changes_to_goal"] = lcg.score
        stats["number_of_lane_changes_to_goal"] = lcg.final
        stats["initial_lane_changes_to_goal"] = lcg.initial
        if aggregate.uses_ego_sorts(scenario.type):
            sorts = interplan.ego_sorts_obstacle(expert_center[:, :2], scenario.obstacle_points, prog.ratio)
            out["ego_sorts_obstacle"] = sorts.score
        score = aggregate.interplan_score(out, scenario.type)
    else:
        score = aggregate.nuplan_score(out)
    result = {**out, **stats, "score": float(score)}
    return {k: float(result[k]) for k in RESULT_KEYS}


__all__ = ["BENCHMARKS", "METRIC_KEYS", "RESULT_KEYS", "STAT_KEYS", "evaluate"]
