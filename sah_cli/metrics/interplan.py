"""Metrics stage, interPlan's extra metrics: ``lane_changes_to_goal`` and ``ego_sorts_obstacle``
(interplan_facts.md 2.2-2.3).

interPlan looks up nuPlan lanes. Here they are ``RoadMap`` lanes, as described in
:mod:`sah_cli.metrics.frames`. A lane's left/right neighbours follow interPlan's
``get_adjacent_lanes``: the map's ``left``/``right`` neighbour, or a successor of a predecessor
(or of a predecessor's neighbour). The candidate whose facing boundary ends within 0.1 m of the
lane's boundary end is kept.

For our long-tail scenarios the obstacles to pass come ready-made in
``Scenario.obstacle_points``: the cones (construction zone), the stopped vehicles (accident zone,
nudge, overtake), or the pedestrians' end points (jaywalker).

Cases where interPlan raises are given a score instead:
- an ego that never touches a lane starts, as in interPlan, in the expert's first lane;
- no lane under the expert: score 1, as nuPlan's progress metric does without an expert route;
- a final lane count the search cannot find (the lanes are not side by side) counts as "not in
  the goal lane";
- no obstacles: ``ego_sorts_obstacle`` passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sah_cli.geometry import Array, arc_length, project_points
from sah_cli.map.model import RoadMap
from sah_cli.metrics.frames import LaneIds, simplify_route

NEIGHBOUR_GAP_M = 0.1  # boundaries of side-by-side lanes end within this distance
UNDEFINED_INITIAL_SCORE = 0.2607  # interPlan's constant when the initial count is undefined


def adjacent_lanes(road_map: RoadMap, lane_id: int) -> tuple[int | None, int | None]:
    """(left, right) neighbour of a lane, as interPlan's ``get_adjacent_lanes``."""
    lanes = road_map.lanes
    lane = lanes[lane_id]
    out: list[int | None] = []
    for side in ("left", "right"):
        cands = []
        own = getattr(lane, side)
        if own is not None and own in lanes:
            cands.append(own)
        before = list(lane.predecessors) + [getattr(lanes[p], side) for p in lane.predecessors
                                            if getattr(lanes[p], side) is not None]
        cands += [s for p in before if p in lanes for s in lanes[p].successors]
        cands = sorted({c for c in cands if c != lane_id and c in lanes})
        if not cands:
            out.append(None)
            continue
        if side == "right":
            gaps = [float(np.linalg.norm(lanes[c].left_boundary[-1] - lane.right_boundary[-1])) for c in cands]
        else:
            gaps = [float(np.linalg.norm(lanes[c].right_boundary[-1] - lane.left_boundary[-1])) for c in cands]
        k = int(np.argmin(gaps))
        out.append(cands[k] if gaps[k] <= NEIGHBOUR_GAP_M else None)
    return out[0], out[1]


def lane_change_count(road_map: RoadMap, current: int, goal: int) -> int | None:
    """Lane changes from ``current`` to ``goal`` (interPlan's ``get_number_of_lane_changes_to_goal``).

    Breadth-first search over side-by-side neighbours, starting from ``goal`` if it lies in
    ``current``'s roadblock. Returns None when ``current`` cannot be reached.
    """
    if current == goal:
        return 0
    lanes = road_map.lanes
    rb = road_map.roadblocks.get(lanes[current].roadblock)
    if rb is None or goal not in rb.lanes:
        return None
    seen = {goal: 0}
    queue = [(goal, 0)]
    while queue:
        lid, n = queue.pop(0)
        seen.setdefault(lid, n)
        for adj in adjacent_lanes(road_map, lid):
            if adj is None:
                continue
            if adj == current:
                return n + 1
            if adj not in seen:
                seen[adj] = n + 1
                queue.append((adj, n + 1))
    return None


@dataclass(frozen=True)
class LaneChangeResult:
    """Result of :func:`lane_changes_to_goal`: ``score``, the lane changes still needed at the end
    (``final``) and at the start (``initial``); nan where undefined."""

    score: float
    final: float
    initial: float


def lane_change_score(initial: int | None, final: int | None) -> float:
    """interPlan's score table: 0/0 -> 1, 0/n -> 0.5, undefined initial -> 0.2607,
    else max(0, 1 - final / initial) (an unknown final counts as not reached)."""
    if initial == 0:
        return 1.0 if final == 0 else 0.5
    if not initial:
        return UNDEFINED_INITIAL_SCORE
    if final is None:
        return 0.0
    return max(0.0, 1.0 - final / initial)


def lane_changes_to_goal(road_map: RoadMap, ego_route: list[LaneIds], expert_route: list[LaneIds]) -> LaneChangeResult:
    """interPlan's ``lane_changes_to_goal``.

    Args:
        ego_route: per frame, the lanes under the ego centre (``frames.lane_route``).
        expert_route: the same for the expert over the same number of frames.
    """
    lanes = road_map.lanes
    expert_simple = [objs[0] for objs in simplify_route(expert_route)]
    if not expert_simple:
        return LaneChangeResult(1.0, float("nan"), float("nan"))
    expert_ids = set(expert_simple)
    ego_simple = [lid for objs in simplify_route(ego_route) for lid in objs
                  if len(objs) == 1 or lid in expert_ids]
    if not ego_simple or ego_simple[0] != expert_simple[0]:
        ego_simple.insert(0, expert_simple[0])
    ego_rbs = [lanes[lid].roadblock for lid in ego_simple]
    expert_rbs = [lanes[lid].roadblock for lid in expert_simple]
    if ego_rbs[-1] != expert_rbs[-1]:
        # the latest expert roadblock the ego visited, and the ego's last lane there
        k = max(i for i, rb in enumerate(expert_rbs) if rb in ego_rbs)
        last_expert = expert_simple[k]
        last_ego = ego_simple[max(i for i, rb in enumerate(ego_rbs) if rb == expert_rbs[k])]
    else:
        last_expert, last_ego = expert_simple[-1], ego_simple[-1]
    # interPlan compares with the expert's second sample when its first two share a roadblock
    e0 = expert_route[0] if expert_route and expert_route[0] else (expert_simple[0],)
    e1 = expert_route[1] if len(expert_route) > 1 and expert_route[1] else ()
    target = e1[0] if e1 and lanes[e0[0]].roadblock == lanes[e1[0]].roadblock else e0[0]
    start = ego_route[0][0] if ego_route and ego_route[0] else ego_simple[0]
    initial = lane_change_count(road_map, start, target) if len(expert_simple) > 1 else 0
    final = lane_change_count(road_map, last_expert, last_ego)
    return LaneChangeResult(lane_change_score(initial, final),
                            float("nan") if final is None else float(final),
                            float("nan") if initial is None else float(initial))


@dataclass(frozen=True)
class SortsResult:
    """Result of :func:`ego_sorts_obstacle`: ``score`` (0/1) and the relative position of the
    farthest obstacle along the expert path (``required_ratio``)."""

    score: float
    required_ratio: float


def ego_sorts_obstacle(expert_xy: Array, obstacles: Array, progress_ratio: float) -> SortsResult:
    """interPlan's ``ego_sorts_*``: pass iff the ego's progress ratio reaches the farthest obstacle.

    Args:
        expert_xy: ``[K, 2]`` expert centre positions (the whole expert trajectory).
        obstacles: ``[M, 2]`` obstacle centres.
        progress_ratio: ``ego_progress_along_expert_route`` ratio.
    """
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    xy = np.asarray(expert_xy, dtype=np.float64).reshape(-1, 2)
    if not len(obstacles) or len(xy) < 2:
        return SortsResult(1.0, 0.0)
    s = arc_length(xy)
    if s[-1] <= 0.0:
        return SortsResult(1.0, 0.0)
    keep = np.r_[True, np.diff(s) > 0]  # repeated expert poses (standing still) add no segment
    s_obs, _ = project_points(xy[keep], s[keep], obstacles)
    need = float(s_obs.max() / s[-1])
    return SortsResult(float(progress_ratio >= need), need)
