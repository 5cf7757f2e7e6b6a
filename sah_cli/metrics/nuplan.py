"""Metrics stage, nuPlan closed-loop metrics: one pure function per metric (pdm_nuplan_facts.md B.4).

Each function takes the shared :class:`~sah_cli.metrics.frames.EgoFrames` of the driven ego (and
the simulated agents where needed) and returns a small frozen result with the score and the
statistics worth a results column. Constants and thresholds are the devkit's configured values.

Where the devkit needs nuPlan map objects, the ``RoadMap`` equivalents of
:mod:`sah_cli.metrics.frames` are used:

- ego_progress_along_expert_route: the expert route is the devkit's linked list of
  (roadblock, baseline) pairs built from the expert centre poses, with ``Roadblock`` for the
  roadblock (its polygon = the union of its lanes) and the centerline of the first lane the expert
  is assigned in that roadblock as the baseline. Progress is the change of arc-length projection
  on the current baseline, plus the devkit's terms for entering the next roadblock and for
  skipped ones.
- driving_direction_compliance and speed_limit_compliance use the lane/connector of the ego centre
  per frame; a connector's limit is the largest limit of the lanes before and after it (as in the
  devkit); a NaN limit means "the map has none" (nuPlan's None), so no violation is counted.
- drivable_area_compliance tests nuPlan's DRIVABLE_AREA layer against the map's drivable polygons
  (lanes, connectors, intersections, car parks, extra areas).

An ego off the map never raises. It gets the devkit's behaviour: no speed-limit or
driving-direction violation, zero progress along the route, and "not in a common lane", which makes
lateral collisions at-fault.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import shapely

from sah_cli.geometry import Array, box_corners, boxes_overlap, project_points
from sah_cli.map.model import RoadMap
from sah_cli.metrics.frames import (EgoFrames, MapIndex, PathLookup, distance_to_drivable, in_drivable_area,
                                    simplify_route)
from sah_cli.sim.types import AgentHistory
from sah_cli.types import DYNAMIC_TYPES, VRU_TYPES, AgentIdx, AgentType

# ---------------------------------------------------------------------------------------------- constants
COLLISION_STOPPED_SPEED = 0.05  # [m/s] ego / track counted as stopped at or below
MAX_COLLISIONS_VRU = 0  # max_violation_threshold_vru
MAX_COLLISIONS_VEHICLE = 0  # max_violation_threshold_vehicle
MAX_COLLISIONS_OBJECT = 1  # max_violation_threshold_object
BEHIND_ANGLE_DEG = 150.0  # a track whose centre is more than this off the ego heading is behind
AHEAD_ANGLE_DEG = 30.0  # ... and less than this is ahead
OBJECT_TYPES = frozenset({AgentType.TRAFFIC_CONE, AgentType.BARRIER, AgentType.CZONE_SIGN,
                          AgentType.GENERIC_OBJECT})

DRIVABLE_TOLERANCE_M = 0.3  # max_violation_threshold of drivable_area_compliance

DIRECTION_HORIZON_S = 1.0  # time_horizon of driving_direction_compliance
DIRECTION_COMPLIANT_M = 2.0  # backward progress below this: score 1
DIRECTION_VIOLATION_M = 6.0  # below this: 0.5; otherwise 0

TTC_STEP_S = 0.1  # time_step_size
TTC_HORIZON_S = 3.0  # time_horizon
TTC_LEAST_MIN_S = 0.95  # least_min_ttc: every frame's TTC must be above it
TTC_STOPPED_SPEED = 5e-3  # [m/s] no TTC while the ego is slower

PROGRESS_THRESHOLD_M = 2.0  # score_progress_threshold of ego_progress_along_expert_route
MIN_PROGRESS_RATIO = 0.2  # min_progress_threshold of ego_is_making_progress

MAX_OVERSPEED_MPS = 2.23  # max_overspeed_value_threshold of speed_limit_compliance



class CollisionType(IntEnum):
    """The devkit's collision classes."""

    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_FRONT = 2
    ACTIVE_REAR = 3
    ACTIVE_LATERAL = 4


def relative_angle(pose: Array, points: Array) -> Array:
    """Angle [rad] between the heading of ``pose`` ``[..., 3]`` and the direction to ``points``
    ``[..., 2]`` (devkit ``get_agent_relative_angle``); nan where the two coincide."""
    d = points[..., :2] - pose[..., :2]
    norm = np.hypot(d[..., 0], d[..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = (np.cos(pose[..., 2]) * d[..., 0] + np.sin(pose[..., 2]) * d[..., 1]) / norm
        return np.arccos(np.clip(cos, -1.0, 1.0))


def _agent_speed(agents: AgentHistory) -> Array:
    """``[N, T]`` speed of dynamic agents (0 for static objects, as the devkit's non-Agent tracks)."""
    v = np.hypot(agents.states[..., AgentIdx.VX], agents.states[..., AgentIdx.VY])
    dynamic = np.isin(agents.types, [int(t) for t in DYNAMIC_TYPES])
    return np.where(dynamic[:, None], v, 0.0)


# ---------------------------------------------------------------------------------------------- collisions
@dataclass(frozen=True, eq=False)
class CollisionResult:
    """Result of :func:`no_ego_at_fault_collisions`.

    Attributes:
        score: 1, 0.5 or 0.
        first_step: ``[N]`` step of the first contact with each agent (-1: never).
        kind: ``[N]`` :class:`CollisionType` of that contact (-1: never).
        at_fault: ``[N]`` the contact is at fault.
        at_fault_steps: ``[T]`` steps with an at-fault collision.
        counts: at-fault collisions per group (``vru``, ``vehicle``, ``object``).
    """

    score: float
    first_step: np.ndarray
    kind: np.ndarray
    at_fault: np.ndarray
    at_fault_steps: np.ndarray
    counts: dict = field(default_factory=dict)

    @property
    def number_at_fault(self) -> int:
        return int(self.at_fault.sum())

    @property
    def number_of_collisions(self) -> int:
        return int((self.first_step >= 0).sum())


def collision_score(n_vru: int, n_vehicle: int, n_object: int) -> float:
    """Product over the groups of max(0, 1 - n / (threshold + 1)) (1 when there is none)."""
    if n_vru + n_vehicle + n_object == 0:
        return 1.0
    out = 1.0
    for n, thr in ((n_vru, MAX_COLLISIONS_VRU), (n_vehicle, MAX_COLLISIONS_VEHICLE), (n_object, MAX_COLLISIONS_OBJECT)):
        out *= max(0.0, 1.0 - n / (thr + 1))
    return out


def no_ego_at_fault_collisions(frames: EgoFrames, agents: AgentHistory) -> CollisionResult:
    """The devkit's ``no_ego_at_fault_collisions``.

    Every agent counts once, at its first contact with the ego box. The contact is classified
    (stopped ego, stopped track, rear, front bumper, lateral) and is at fault for a front or
    stopped-track collision, or a lateral one while the ego straddles lanes or leaves the lanes
    (``frames.in_common`` False).
    """
    n, T = agents.states.shape[:2]
    first = np.full(n, -1, dtype=np.int64)
    kind = np.full(n, -1, dtype=np.int64)
    at_fault = np.zeros(n, dtype=bool)
    fault_steps = np.zeros(T, dtype=bool)
    if n:
        p = frames.params
        a_xy = agents.states[..., :2]
        # Shape: (N, T) cheap pre-filter on the centre distance before the box test.
        reach = 0.5 * (np.hypot(p.length, p.width) + np.hypot(agents.size[:, 0], agents.size[:, 1]))
        dist = np.linalg.norm(a_xy - frames.center[None, :, :2], axis=-1)
        cand = agents.valid & (dist <= reach[:, None])
        hit = np.zeros((n, T), dtype=bool)
        if cand.any():
            ai, ti = np.nonzero(cand)
            s = agents.states[ai, ti]
            a_box = box_corners(s[:, 0], s[:, 1], s[:, 2], agents.size[ai, 0], agents.size[ai, 1])
            hit[ai, ti] = boxes_overlap(frames.corners[ti], a_box)
        ever = hit.any(axis=1)
        first[ever] = np.argmax(hit[ever], axis=1)
        speed = _agent_speed(agents)
        types = agents.types
        for k in np.flatnonzero(ever):
            t = int(first[k])
            st = agents.states[k, t]
            if frames.speed[t] <= COLLISION_STOPPED_SPEED:
                kind[k] = CollisionType.STOPPED_EGO
            elif int(types[k]) not in DYNAMIC_TYPES or speed[k, t] <= COLLISION_STOPPED_SPEED:
                kind[k] = CollisionType.STOPPED_TRACK
            elif relative_angle(frames.rear[t], st[:2]) > np.deg2rad(BEHIND_ANGLE_DEG):
                kind[k] = CollisionType.ACTIVE_REAR
            else:
                fl, fr = frames.corners[t, 0], frames.corners[t, 3]
                bumper = np.stack([fl, fr, fr, fl])  # the front edge as a degenerate quad for SAT
                box = box_corners(st[0], st[1], st[2], agents.size[k, 0], agents.size[k, 1])
                front = bool(boxes_overlap(bumper, box))
                kind[k] = CollisionType.ACTIVE_FRONT if front else CollisionType.ACTIVE_LATERAL
            at_fault[k] = kind[k] in (CollisionType.ACTIVE_FRONT, CollisionType.STOPPED_TRACK) or (
                kind[k] == CollisionType.ACTIVE_LATERAL and not frames.in_common[t])
            if at_fault[k]:
                fault_steps[t] = True
    groups = {
        "vru": int(sum(at_fault[k] for k in range(n) if int(agents.types[k]) in VRU_TYPES)),
        "vehicle": int(sum(at_fault[k] for k in range(n) if int(agents.types[k]) == AgentType.VEHICLE)),
        "object": int(sum(at_fault[k] for k in range(n) if int(agents.types[k]) in OBJECT_TYPES)),
    }
    score = collision_score(groups["vru"], groups["vehicle"], groups["object"])
    return CollisionResult(score, first, kind, at_fault, fault_steps, groups)


# ---------------------------------------------------------------------------------------------- TTC
@dataclass(frozen=True, eq=False)
class TTCResult:
    """Result of :func:`time_to_collision_within_bound`: ``score`` and ``ttc`` ``[T]`` [s] (inf: none)."""

    score: float
    ttc: np.ndarray

    @property
    def min_ttc(self) -> float:
        return float(self.ttc.min()) if len(self.ttc) else float("inf")


def time_to_collision_within_bound(frames: EgoFrames, agents: AgentHistory, collisions: CollisionResult,
                                   step_s: float = TTC_STEP_S, horizon_s: float = TTC_HORIZON_S,
                                   least_min_ttc_s: float = TTC_LEAST_MIN_S) -> TTCResult:
    """The devkit's ``time_to_collision_within_bound``.

    Per frame: 0 at an at-fault collision; undefined (inf) when the ego is stopped or no track
    qualifies. Tracks qualify when not yet collided and ahead (< 30 deg), or not behind (<= 150 deg)
    while the ego straddles lanes or has its rear axle in an intersection. Ego (along its heading)
    and tracks (along theirs) move at constant speed. The first of the steps 0.1, 0.2, ... 2.9 s
    with a box overlap gives the TTC. Pairs are pre-filtered with boxes stretched over the horizon.
    Score 1 iff every frame's TTC is above ``least_min_ttc_s``.
    """
    T = frames.num_frames
    ttc = np.full(T, np.inf)
    ttc[collisions.at_fault_steps] = 0.0
    n = agents.states.shape[0]
    moving = (frames.speed > TTC_STOPPED_SPEED) & ~collisions.at_fault_steps
    if n and moving.any():
        steps = np.arange(T)
        collided = (collisions.first_step[:, None] >= 0) & (collisions.first_step[:, None] <= steps[None])
        ang = relative_angle(frames.rear[None], agents.states[..., :2])  # Shape: (N, T)
        ahead = ang < np.deg2rad(AHEAD_ANGLE_DEG)
        not_behind = ~(ang > np.deg2rad(BEHIND_ANGLE_DEG))
        wide = ~frames.in_common | frames.rear_in_intersection
        cand = agents.valid & ~collided & moving[None] & (ahead | (wide[None] & not_behind))
        if cand.any():
            ai, ti = np.nonzero(cand)
            k_h = horizon_s / step_s
            c_e = frames.center[ti]
            d_e = (frames.speed[ti] * step_s)[:, None] * np.stack([np.cos(c_e[:, 2]), np.sin(c_e[:, 2])], -1)
            s_a = agents.states[ai, ti]
            v_a = _agent_speed(agents)[ai, ti]
            d_a = (v_a * step_s)[:, None] * np.stack([np.cos(s_a[:, 2]), np.sin(s_a[:, 2])], -1)
            L, W = frames.params.length, frames.params.width
            la, wa = agents.size[ai, 0], agents.size[ai, 1]
            # Elongated boxes covering the whole horizon (devkit _get_relevant_tracks); boxes whose
            # circumscribed circles are apart cannot overlap, so only the others get the SAT test.
            e_mid = c_e[:, :2] + 0.5 * k_h * d_e
            a_mid = s_a[:, :2] + 0.5 * k_h * d_a
            e_len = L + k_h * np.hypot(d_e[:, 0], d_e[:, 1])
            a_len = la + k_h * np.hypot(d_a[:, 0], d_a[:, 1])
            reach = 0.5 * (np.hypot(e_len, W) + np.hypot(a_len, wa))
            rel = np.linalg.norm(e_mid - a_mid, axis=1) <= reach
            if rel.any():
                e_box = box_corners(e_mid[rel, 0], e_mid[rel, 1], c_e[rel, 2], e_len[rel], W)
                a_box = box_corners(a_mid[rel, 0], a_mid[rel, 1], s_a[rel, 2], a_len[rel], wa[rel])
                rel[rel] = boxes_overlap(e_box, a_box)
            if rel.any():
                ai, ti = ai[rel], ti[rel]
                c_e, d_e, s_a, d_a, la, wa = c_e[rel], d_e[rel], s_a[rel], d_a[rel], la[rel], wa[rel]
                times = np.arange(step_s, horizon_s, step_s)
                k = np.arange(1, len(times) + 1, dtype=np.float64)
                # Shape: (P, K) projected centres of ego and track at each step.
                ex = c_e[:, None, 0] + k[None] * d_e[:, None, 0]
                ey = c_e[:, None, 1] + k[None] * d_e[:, None, 1]
                ax = s_a[:, None, 0] + k[None] * d_a[:, None, 0]
                ay = s_a[:, None, 1] + k[None] * d_a[:, None, 1]
                hit = boxes_overlap(box_corners(ex, ey, c_e[:, None, 2], L, W),
                                    box_corners(ax, ay, s_a[:, None, 2], la[:, None], wa[:, None]))
                pair_ttc = np.where(hit.any(1), times[np.argmax(hit, axis=1)], np.inf)
                np.minimum.at(ttc, ti, pair_ttc)
    score = float(np.all(ttc > least_min_ttc_s))
    return TTCResult(score, ttc)


# ---------------------------------------------------------------------------------------------- drivable area
@dataclass(frozen=True)
class DrivableResult:
    """Result of :func:`drivable_area_compliance`: ``score`` and the largest distance [m] of a corner
    outside the drivable area (0 if none)."""

    score: float
    max_distance_m: float


def drivable_area_compliance(index: MapIndex, frames: EgoFrames,
                             tolerance_m: float = DRIVABLE_TOLERANCE_M) -> DrivableResult:
    """The devkit's ``drivable_area_compliance``.

    A corner is outside when it is under no lane/connector and not in the drivable area. It is far
    unless it is within ``tolerance_m`` of the ego centre's lanes or of the drivable area. Score 0
    if a corner is far at any frame.
    """
    road_map = index.map
    T = frames.num_frames
    no_lane = np.array([[not c for c in frame] for frame in frames.corner_route], dtype=bool).reshape(T, 4)
    if not no_lane.any():
        return DrivableResult(1.0, 0.0)
    ti, ci = np.nonzero(no_lane)
    pts = frames.corners[ti, ci]
    outside = ~in_drivable_area(index, pts)
    if not outside.any():
        return DrivableResult(1.0, 0.0)
    ti, pts = ti[outside], pts[outside]
    dist = distance_to_drivable(index, pts)
    far = ~(dist < tolerance_m)
    for j in np.flatnonzero(far):
        route = frames.route[ti[j]]
        if route:
            p = shapely.Point(float(pts[j, 0]), float(pts[j, 1]))
            if min(road_map.lanes[lid].polygon.distance(p) for lid in route) < tolerance_m:
                far[j] = False
    return DrivableResult(0.0 if far.any() else 1.0, float(dist.max()))


# ---------------------------------------------------------------------------------------------- direction
@dataclass(frozen=True)
class DirectionResult:
    """Result of :func:`driving_direction_compliance`: ``score`` (1 / 0.5 / 0) and the most negative
    progress [m] along the lane direction in any window."""

    score: float
    min_progress_m: float


def _baseline_projection(road_map: RoadMap, lane_of_frame: list[int | None], xy: Array) -> Array:
    """Arc-length projection ``[T]`` of each point on its frame's lane centerline (nan: no lane)."""
    out = np.full(len(lane_of_frame), np.nan)
    lanes = np.array([-1 if lid is None else lid for lid in lane_of_frame], dtype=np.int64)
    for lid in np.unique(lanes[lanes >= 0]):
        m = lanes == lid
        ln = road_map.lanes[int(lid)]
        out[m] = project_points(ln.centerline, ln.s, xy[m])[0]
    return out


def driving_direction_compliance(road_map: RoadMap, frames: EgoFrames, horizon_s: float = DIRECTION_HORIZON_S,
                                 compliant_m: float = DIRECTION_COMPLIANT_M,
                                 violation_m: float = DIRECTION_VIOLATION_M) -> DirectionResult:
    """The devkit's ``driving_direction_compliance``.

    Per frame, the progress along the centerline of the centre's (first) lane: 0 off the lanes
    and at the frame a new lane is entered. It is summed over windows of the last ``horizon_s`` (the
    frame and the ``horizon_s / dt`` before it). m = |min window sum|: score 1 if m < 2 m, 0.5 if
    m < 6 m, else 0.
    """
    route = frames.route
    first = [r[0] if r else None for r in route]
    s = _baseline_projection(road_map, first, frames.center[:, :2])
    prog = np.zeros(len(route))
    prev_id, prev_s = (first[0] if first else None), None
    for i, lid in enumerate(first):
        if lid is None:
            continue
        if prev_id is not None and lid == prev_id:
            d = float(s[i])
            # devkit: a projection of exactly 0 counts as "not set" (truthiness test)
            prog[i] = d - prev_s if (prev_s is not None and d) else 0.0
            prev_s = d
        else:
            prev_s = None
            prev_id = lid
    n = int(horizon_s / frames.dt + 1e-9) if len(prog) > 1 else 0
    c = np.concatenate([[0.0], np.cumsum(prog)])
    idx = np.arange(len(prog))
    window = c[idx + 1] - c[np.maximum(0, idx - n)]
    m = abs(float(window.min())) if len(window) else 0.0
    score = 1.0 if m < compliant_m else 0.5 if m < violation_m else 0.0
    return DirectionResult(score, -m)


# ---------------------------------------------------------------------------------------------- progress
@dataclass(frozen=True)
class ProgressResult:
    """Result of :func:`ego_progress_along_expert_route`: ``ratio`` in [0, 1] (the score), the ego's
    and the expert's total progress [m] along the expert route (nan when it has no lanes)."""

    ratio: float
    ego_m: float
    expert_m: float


def route_baselines(index: MapIndex, expert: PathLookup) -> list[tuple[int, int]]:
    """The devkit's roadblock/baseline linked list: (roadblock id, lane id of its baseline) for each
    new roadblock along the simplified expert route (first object of each entry)."""
    pairs: list[tuple[int, int]] = []
    for objs in simplify_route(list(expert.route)):
        lid = objs[0]
        rb = index.map.lanes[lid].roadblock
        if not pairs or pairs[-1][0] != rb:
            pairs.append((rb, lid))
    return pairs


def per_frame_route_progress(road_map: RoadMap, pairs: list[tuple[int, int]], xy: Array,
                             roadblocks: list[frozenset[int]]) -> Array:
    """The devkit's ``PerFrameProgressAlongRouteComputer``.

    Args:
        pairs: (roadblock, baseline lane) of the route, from :func:`route_baselines`.
        xy: ``[T, 2]`` centre positions.
        roadblocks: per position, the roadblocks containing it.
    Returns:
        ``[T]`` progress per frame [m] (0 for the first frame).
    """
    lanes = [road_map.lanes[lid] for _, lid in pairs]

    def proj(j: int, pts: Array) -> Array:
        return project_points(lanes[j].centerline, lanes[j].s, np.atleast_2d(pts))[0]

    # Shape: (R, T) projections on the route baselines. Only a frame inside the roadblock is ever
    # projected on its baseline (and the first frame on the first one), so only those are computed.
    on = np.full((len(pairs), len(xy)), np.nan)
    for j, (rb, _) in enumerate(pairs):
        need = np.array([rb in r for r in roadblocks], dtype=bool)
        if j == 0 and len(xy):
            need[0] = True
        if need.any():
            on[j, need] = proj(j, xy[need])
    progress = np.zeros(len(xy))
    cur = 0
    prev = float(on[0, 0]) if len(xy) else 0.0
    for i in range(1, len(xy)):
        if pairs[cur][0] in roadblocks[i]:
            d = float(on[cur, i])
            progress[i] = d - prev
            prev = d
            continue
        skipped_progress, skipped = 0.0, None
        nxt = cur + 1
        while nxt < len(pairs):
            if pairs[nxt][0] in roadblocks[i]:
                in_prev = lanes[cur].length - prev
                prev_last = lanes[cur].centerline[-1]
                cur = nxt
                d = float(on[cur, i])
                progress[i] = in_prev + (d - float(proj(cur, prev_last)[0])) + skipped_progress
                prev = d
                break
            if nxt == len(pairs) - 1:
                break
            prev_last = lanes[skipped if skipped is not None else cur].centerline[-1]
            skipped = nxt
            start = float(proj(skipped, prev_last)[0])
            nxt += 1
            skipped_progress += float(proj(skipped, lanes[nxt].centerline[0])[0]) - start
    return progress


def ego_progress_along_expert_route(index: MapIndex, ego: PathLookup, expert: PathLookup,
                                    threshold_m: float = PROGRESS_THRESHOLD_M) -> ProgressResult:
    """The devkit's ``ego_progress_along_expert_route``.

    Ratio = 0 if the ego's total progress is below -``threshold_m``, else
    min(1, max(ego, threshold) / max(expert, threshold)); 1 when no lane can be assigned to the expert.
    """
    pairs = route_baselines(index, expert)
    if not pairs:
        return ProgressResult(1.0, float("nan"), 0.0)
    road_map = index.map
    ego_m = float(per_frame_route_progress(road_map, pairs, ego.center[:, :2], ego.roadblocks(index)).sum())
    expert_m = float(per_frame_route_progress(road_map, pairs, expert.center[:, :2], expert.roadblocks(index)).sum())
    if ego_m < -threshold_m:
        ratio = 0.0
    else:
        ratio = min(1.0, max(ego_m, threshold_m) / max(expert_m, threshold_m))
    return ProgressResult(float(ratio), ego_m, expert_m)


def ego_is_making_progress(ratio: float, min_ratio: float = MIN_PROGRESS_RATIO) -> float:
    """1 if the progress ratio is at least ``min_ratio`` (0.2), else 0."""
    return float(ratio >= min_ratio)


# ---------------------------------------------------------------------------------------------- speed limit
@dataclass(frozen=True)
class SpeedLimitResult:
    """Result of :func:`speed_limit_compliance`: ``score`` and the largest overspeed [m/s]."""

    score: float
    max_overspeed_mps: float


def _limit_of(road_map: RoadMap, objs: tuple[int, ...]) -> float:
    """Speed limit [m/s] at a frame's lanes (nan: unknown, so no violation)."""
    lanes = road_map.lanes
    if not lanes[objs[0]].is_connector:
        limits = [lanes[objs[0]].speed_limit]
    else:
        limits = [lanes[e].speed_limit for o in objs for e in (*lanes[o].successors, *lanes[o].predecessors)]
    # devkit: all limits must be set (None or 0 there; NaN here) for a violation to count
    if not limits or not all(np.isfinite(v) and v for v in limits):
        return float("nan")
    return float(max(limits))


def speed_limit_compliance(road_map: RoadMap, frames: EgoFrames,
                           max_overspeed_mps: float = MAX_OVERSPEED_MPS) -> SpeedLimitResult:
    """The devkit's ``speed_limit_compliance``: 1 - sum(overspeed) dt / (2.23 m/s x duration), >= 0.

    The limit is the centre lane's, or for connectors the largest limit of the lanes before and
    after them; frames off the lanes or without a limit have no overspeed.
    """
    cache: dict[tuple[int, ...], float] = {}
    limit = np.full(frames.num_frames, np.nan)
    for i, objs in enumerate(frames.route):
        if objs:
            if objs not in cache:
                cache[objs] = _limit_of(road_map, objs)
            limit[i] = cache[objs]
    over = np.where(np.isfinite(limit), frames.speed - np.nan_to_num(limit), 0.0)
    over = np.maximum(over, 0.0)
    duration = (frames.num_frames - 1) * frames.dt
    if not over.any() or duration <= 0:
        return SpeedLimitResult(1.0, float(over.max()) if len(over) else 0.0)
    loss = over.sum() * frames.dt / (max(max_overspeed_mps, 1e-3) * duration)
    return SpeedLimitResult(float(max(0.0, 1.0 - loss)), float(over.max()))
