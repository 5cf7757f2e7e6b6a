"""Recipes for the 8 interPlan long-tail types (30 s, ending early at the goal).

Layouts follow interplan_facts.md §1.3-1.7 and §5: obstacles 20-60 m ahead of the ego at t = 0,
cones 0.5 m cubes with a slow worker, 2-3 crashed cars at odd yaws, triggered pedestrians
(optionally behind a stopped bus), a parked car protruding 0.6-1.6 m into the lane, a stopped
car to overtake through the oncoming lane with none / medium / high oncoming traffic, and lane
changes to a goal lane through traffic with integer gaps of 10-99 / 10-49 / 10-32 m.
"""

from __future__ import annotations

import numpy as np

from sah_cli.geometry import box_corners, project_points
from sah_cli.scenario.actors import BypassSpec, PedestrianSpec, StaticSpec
from sah_cli.scenario.paths import follow_route
from sah_cli.scenario.recipes.common import (
    Plan,
    RecipeRejected,
    ego_box,
    ego_spec,
    lane_point,
    route_from,
    side_offset,
    spawn_traffic,
    town_map,
    vehicle_size,
)
from sah_cli.types import AgentType, Behavior, TurnKind

DURATION = 30.0
ROUTE_LEN = 900.0
BUS = (7.46, 2.08, 1.95)
CONE = (0.5, 0.5, 0.5)


def _pick(rng, items):
    if not items:
        raise RecipeRejected("no place in this town fits the recipe")
    return items[int(rng.integers(len(items)))]


def _straight_run(m, lane: int, need: float) -> bool:
    """Whether ``need`` metres ahead of the lane start stay on plain lanes (no junction)."""
    return m.lanes[lane].length >= need


def _obstacle_setup(rng, town: str, side: str, min_len: float = 100.0):
    """Pick an ego lane with a free side lane: ``side`` = 'neighbour' (same direction) or 'oncoming'."""
    m = town_map(town, int(rng.integers(1 << 30)))
    cands = []
    for lid in sorted(m.lanes):
        ln = m.lanes[lid]
        if ln.is_connector or ln.length < min_len:
            continue
        curv = np.abs(np.diff(np.unwrap(ln.headings))).sum()
        if curv > 0.35:
            continue  # keep obstacle scenes on gentle roads
        offside = ln.right if m.left_hand else ln.left
        if side == "neighbour" and offside is not None:
            cands.append((lid, offside))
        elif side == "oncoming" and offside is None and ln.oncoming is not None:
            cands.append((lid, ln.oncoming))
    lane, side_lane = _pick(rng, cands)
    return m, lane, side_lane


def _ego_and_obstacle_positions(rng, m, lane: int, obstacle_span: float) -> tuple[float, float, float]:
    """Ego start s (log start), speed, and the s of the first obstacle in the same lane."""
    ln = m.lanes[lane]
    speed = float(ln.speed_limit * rng.uniform(0.55, 0.8))
    ahead_t0 = float(rng.uniform(25.0, 55.0))  # obstacle distance at t = 0
    s_first = ahead_t0 + 2.0 * speed + 4.049  # the log starts 2 s before t = 0
    s_ego = 2.0
    if s_ego + s_first + obstacle_span + 40.0 > ln.length:
        raise RecipeRejected("lane too short for the obstacle layout")
    return s_ego, speed, s_ego + s_first


def _plan_base(m, town, lane, s_ego, speed, rng, route=None) -> Plan:
    route = route or route_from(m, lane, ROUTE_LEN, rng)
    ego = ego_spec(m, lane, s_ego, speed, route, rng)
    ego.lane_changes = False
    return Plan(town=town, map=m, duration_s=DURATION, vehicles=[ego], long_tail=True,
                reference_lanes=(lane,), goal_lanes=tuple(follow_route(m, lane, route, 0.0)[0]))


def _offside_is_left(m) -> bool:
    return not m.left_hand


def construction_zone(rng, town):
    side = "neighbour" if rng.random() < 0.7 else "oncoming"
    m, lane, side_lane = _obstacle_setup(rng, town, side)
    layout = "ring" if rng.random() < 0.4 else "line"
    span = 8.0 if layout == "ring" else float(rng.uniform(5.0, 14.0))
    s_ego, speed, s0 = _ego_and_obstacle_positions(rng, m, lane, span)
    plan = _plan_base(m, town, lane, s_ego, speed, rng)
    cones = []
    if layout == "ring":
        r = float(rng.uniform(1.0, 1.3))
        sc = s0 + r
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            cones.append(lane_point(m, lane, sc + r * np.cos(a), r * np.sin(a))[:2])
        worker = lane_point(m, lane, sc, 0.0)[:2]
    else:
        n = int(rng.integers(3, 9))
        lat = float(rng.uniform(-0.5, 0.5))
        for k in range(n):
            cones.append(lane_point(m, lane, s0 + span * k / max(n - 1, 1), lat + float(rng.uniform(-0.2, 0.2)))[:2])
        worker = lane_point(m, lane, s0 + span / 2, lat - 0.9 if lat > 0 else lat + 0.9)[:2]
    for x, y in cones:
        plan.statics.append(StaticSpec(x, y, float(rng.uniform(-np.pi, np.pi)), *CONE, AgentType.TRAFFIC_CONE))
    wx, wy = worker
    plan.pedestrians.append(PedestrianSpec(start=np.array([wx, wy]), end=np.array([wx + 0.7, wy + 0.7]),
                                           speed=0.07, start_time=0.0))
    corners = [box_corners(st.x, st.y, st.yaw, st.length, st.width) for st in plan.statics]
    corners.append(box_corners(wx, wy, 0.0, 2.0, 2.0))  # the worker's walking area
    off = side_offset(m, lane, corners, _offside_is_left(m))
    plan.bypass = BypassSpec(obstacles=tuple(range(len(plan.statics))), offset=off, side_lanes=(side_lane,),
                             pedestrians=(0,))
    plan.obstacle_points = np.array(cones)
    plan.meta = {"layout": layout, "cones": len(cones), "pass_through": side}
    if side == "neighbour" and rng.random() < 0.5:
        _low_traffic(plan, rng, lane)
    return plan


def _low_traffic(plan: Plan, rng, lane: int) -> None:
    m = plan.map
    x, y, h = lane_point(m, lane, plan.vehicles[0].s)
    boxes = [ego_box(x, y, h, grow=3.0)] + [box_corners(st.x, st.y, st.yaw, st.length + 30, st.width + 3)
                                            for st in plan.statics]
    lanes = [lid for lid in m.lanes_near(np.array([x, y]), 120.0) if lid != lane and not m.lanes[lid].is_connector]
    plan.vehicles += spawn_traffic(m, rng, np.array([x, y]), 120.0, (10.0, 99.0), boxes, lanes=lanes,
                                   lane_changes=False)


def accident_zone(rng, town):
    side = "neighbour" if rng.random() < 0.6 else "oncoming"
    m, lane, side_lane = _obstacle_setup(rng, town, side)
    n = int(rng.integers(2, 4))
    s_ego, speed, s0 = _ego_and_obstacle_positions(rng, m, lane, 6.0 * n)
    plan = _plan_base(m, town, lane, s_ego, speed, rng)
    s = s0
    sign = float(rng.choice([-1.0, 1.0]))
    pts = []
    for _ in range(n):
        length, width, height = vehicle_size(rng)
        # crashed orientations: alternating yaws of 12-26 degrees off the lane, so consecutive cars
        # differ by 24-52 degrees and the wreck stays passable within the neighbour lane
        yaw_rel = sign * float(np.radians(rng.uniform(12.0, 26.0)))
        sign = -sign
        half_len = 0.5 * (abs(np.cos(yaw_rel)) * length + abs(np.sin(yaw_rel)) * width)
        s += half_len
        x, y, h = lane_point(m, lane, s, float(rng.uniform(-0.25, 0.25)))
        plan.statics.append(StaticSpec(x, y, h + yaw_rel, length, width, height, AgentType.VEHICLE))
        pts.append((x, y))
        s += half_len + float(rng.uniform(3.2, 5.6)) - 2.0
    corners = [box_corners(st.x, st.y, st.yaw, st.length, st.width) for st in plan.statics]
    off = side_offset(m, lane, corners, _offside_is_left(m))
    if abs(off) > m.lanes[lane].width + 0.6:
        raise RecipeRejected("crashed cars spread too wide to pass in one lane")
    plan.bypass = BypassSpec(obstacles=tuple(range(n)), offset=off, side_lanes=(side_lane,))
    plan.obstacle_points = np.array(pts)
    plan.meta = {"crashed_cars": n, "pass_through": side}
    return plan


def jaywalker(rng, town):
    use_bus = rng.random() < 0.4
    m = town_map(town, int(rng.integers(1 << 30)))
    cands = []
    for lid in sorted(m.lanes):
        ln = m.lanes[lid]
        if ln.is_connector or ln.length < 110 or np.abs(np.diff(np.unwrap(ln.headings))).sum() > 0.35:
            continue
        near = ln.left if m.left_hand else ln.right  # nearside neighbour, where the bus stands
        if use_bus and near is None:
            continue
        cands.append((lid, near))
    lane, near = _pick(rng, cands)
    ln = m.lanes[lane]
    speed = float(ln.speed_limit * rng.uniform(0.6, 0.85))
    ahead = float(rng.uniform(30.0, 55.0))
    s_cross = 2.0 + 2.0 * speed + ahead
    if s_cross + 40 > ln.length:
        raise RecipeRejected("lane too short")
    plan = _plan_base(m, town, lane, 2.0, speed, rng)
    nearside = 1.0 if m.left_hand else -1.0  # lateral sign of the nearside (kerb side)
    n = int(rng.integers(1, 4))
    ends = []
    for k in range(n):
        length = float(rng.uniform(7.0, 16.0))
        ang = np.radians(rng.uniform(-50, 50)) if rng.random() < 0.4 else 0.0
        s_k = s_cross + 4.0 * k
        # start beyond the nearside edge of the ego lane and walk across it (optionally diagonally)
        start_lat = nearside * (ln.width / 2 + (ln.width if use_bus and near is not None else 0.0) + 1.0)
        sx, sy, h = lane_point(m, lane, s_k, start_lat)
        direction = h - nearside * np.pi / 2 + ang
        end = np.array([sx + np.cos(direction) * length, sy + np.sin(direction) * length])
        walk_time = float(rng.uniform(15.0, 18.0))
        plan.pedestrians.append(PedestrianSpec(start=np.array([sx, sy]), end=end, speed=max(length / walk_time, 0.5),
                                               trigger_distance=50.0))
        ends.append(end)
    if use_bus:
        # stopped bus in the nearside lane, its front just behind the first pedestrian's start
        bx, by, bh = lane_point(m, near, 0.0)
        sb, _ = project_points(m.lanes[near].centerline, m.lanes[near].s,
                               np.array([lane_point(m, lane, s_cross)[:2]]))
        bx, by, bh = lane_point(m, near, float(sb[0]) - 1.8 - BUS[0] / 2)
        plan.statics.append(StaticSpec(bx, by, bh, *BUS, AgentType.VEHICLE))
    plan.obstacle_points = np.array(ends)
    plan.meta = {"pedestrians": n, "bus": bool(use_bus)}
    return plan


def nudge(rng, town):
    m = town_map(town, int(rng.integers(1 << 30)))
    cands = []
    for lid in sorted(m.lanes):
        ln = m.lanes[lid]
        if ln.is_connector or ln.length < 130 or np.abs(np.diff(np.unwrap(ln.headings))).sum() > 0.35:
            continue
        nearside = ln.left if m.left_hand else ln.right
        offside = ln.right if m.left_hand else ln.left
        if nearside is None and (offside is not None or ln.oncoming is not None):
            cands.append((lid, offside if offside is not None else ln.oncoming))
    lane, side_lane = _pick(rng, cands)
    s_ego, speed, s0 = _ego_and_obstacle_positions(rng, m, lane, 6.0)
    plan = _plan_base(m, town, lane, s_ego, speed, rng)
    ln = m.lanes[lane]
    length, width, height = vehicle_size(rng)
    intrusion = float(rng.uniform(0.6, 1.6))
    nearside = 1.0 if m.left_hand else -1.0
    lat = nearside * (ln.width / 2 + width / 2 - intrusion)
    x, y, h = lane_point(m, lane, s0 + length / 2, lat)
    plan.statics.append(StaticSpec(x, y, h + float(rng.uniform(-0.05, 0.05)), length, width, height,
                                   AgentType.VEHICLE))
    corners = [box_corners(x, y, h, length, width)]
    off = side_offset(m, lane, corners, _offside_is_left(m), clearance=0.7)
    plan.bypass = BypassSpec(obstacles=(0,), offset=off, side_lanes=(side_lane,))
    plan.obstacle_points = np.array([[x, y]])
    plan.meta = {"intrusion_m": round(intrusion, 2)}
    return plan


def overtake(rng, town):
    m, lane, onc = _obstacle_setup(rng, town, "oncoming", min_len=100.0)
    s_ego, speed, s0 = _ego_and_obstacle_positions(rng, m, lane, 6.0)
    plan = _plan_base(m, town, lane, s_ego, speed, rng)
    length, width, height = vehicle_size(rng)
    x, y, h = lane_point(m, lane, s0 + length / 2, float(rng.uniform(-0.4, 0.4)))
    plan.statics.append(StaticSpec(x, y, h, length, width, height, AgentType.VEHICLE))
    corners = [box_corners(x, y, h, length, width)]
    off = side_offset(m, lane, corners, _offside_is_left(m))
    plan.bypass = BypassSpec(obstacles=(0,), offset=off, side_lanes=(onc,))
    plan.obstacle_points = np.array([[x, y]])
    density = str(rng.choice(["none", "medium", "high"]))
    if density != "none":
        gap = (10.0, 50.0) if density == "medium" else (10.0, 33.0)
        # a finite platoon on the oncoming lane around the obstacle (interPlan spawns +-50 m)
        onc_ln = m.lanes[onc]
        s_obs, _ = project_points(onc_ln.centerline, onc_ln.s, np.array([[x, y]]))
        lo, hi = float(s_obs[0]) - 60.0, float(s_obs[0]) + 110.0
        boxes = [box_corners(x, y, h, length + 4, width + 2)]
        specs = spawn_traffic(m, rng, np.array([x, y]), 200.0, gap, boxes, lanes=[onc], lane_changes=False,
                              base_speed=float(onc_ln.speed_limit * 0.7))
        plan.vehicles += [v for v in specs if lo <= v.s <= hi]
    plan.meta = {"oncoming": density}
    return plan


def _density(rng, town, gap: tuple[float, float], name: str):
    m = town_map(town, int(rng.integers(1 << 30)))
    cands = []
    for lid in sorted(m.lanes):
        ln = m.lanes[lid]
        if ln.is_connector or ln.length < 90:
            continue
        rb = m.roadblocks[ln.roadblock]
        if len(rb.lanes) < 2:
            continue
        for c in ln.successors:
            cl = m.lanes[c]
            if cl.turn not in (TurnKind.LEFT, TurnKind.RIGHT):
                continue
            # a neighbour lane from which this turn cannot be made: the ego starts there, one lane
            # change away from the goal lane (as interPlan's goal lane next to the ego's)
            for other in (ln.left, ln.right):
                if other is None or other not in rb.lanes:
                    continue
                if not any(m.lanes[x].roadblock == cl.roadblock for x in m.lanes[other].successors):
                    cands.append((other, lid, c))
    ego_lane, target, conn = _pick(rng, cands)
    ln = m.lanes[ego_lane]
    behavior = Behavior(int(rng.choice([Behavior.ASSERTIVE, Behavior.MIXED, Behavior.CAUTIOUS])))
    route = route_from(m, target, ROUTE_LEN, rng, via=conn)
    # far from the junction, as interPlan's long approaches (the lane change has room; a planner
    # that cannot change lanes still makes some progress before the lane ends)
    s_ego = float(rng.uniform(0.05, 0.25) * ln.length)
    speed = float(ln.speed_limit * rng.uniform(0.5, 0.7))
    ego = ego_spec(m, ego_lane, s_ego, speed, route, rng)
    ego.target_lanes = tuple(follow_route(m, target, route, 0.0)[0])
    ego.stop_at_end = False
    plan = Plan(town=town, map=m, duration_s=DURATION, vehicles=[ego], long_tail=True, agent_behavior=behavior,
                reference_lanes=(target,), goal_lanes=ego.target_lanes)
    x, y, h = lane_point(m, ego_lane, s_ego)
    tx, ty, _ = lane_point(m, target, s_ego)
    plan.reference_start = np.array([tx, ty])
    boxes = [ego_box(x, y, h, grow=3.0)]
    rb_lanes = list(m.roadblocks[ln.roadblock].lanes)
    lanes = list(rb_lanes)
    for lid in rb_lanes:  # and the lanes feeding the roadblock, so traffic keeps coming
        lanes += [p for p in m.lanes[lid].predecessors]
        for p in m.lanes[lid].predecessors:
            lanes += list(m.lanes[p].predecessors)
    plan.vehicles += spawn_traffic(m, rng, np.array([x, y]), 90.0, gap, boxes, lanes=lanes, behavior=behavior,
                                   lane_changes=False, base_speed=speed, allow_connectors=True)
    plan.meta = {"gap_range_m": list(gap), "behavior": behavior.name.lower()}
    return plan


def low_traffic_density(rng, town):
    return _density(rng, town, (10.0, 100.0), "low")


def medium_traffic_density(rng, town):
    return _density(rng, town, (10.0, 50.0), "medium")


def high_traffic_density(rng, town):
    return _density(rng, town, (10.0, 33.0), "high")


RECIPES = {
    "construction_zone": construction_zone,
    "accident_zone": accident_zone,
    "jaywalker": jaywalker,
    "nudge": nudge,
    "overtake": overtake,
    "low_traffic_density": low_traffic_density,
    "medium_traffic_density": medium_traffic_density,
    "high_traffic_density": high_traffic_density,
}

TOWN_CHOICES = {
    "construction_zone": ("las_vegas", "singapore", "boston"),
    "accident_zone": ("singapore", "las_vegas", "pittsburgh"),
    "jaywalker": ("singapore", "boston", "las_vegas"),
    "nudge": ("singapore", "pittsburgh", "boston"),
    "overtake": ("boston", "pittsburgh"),
    "low_traffic_density": ("las_vegas", "singapore"),
    "medium_traffic_density": ("las_vegas", "singapore"),
    "high_traffic_density": ("las_vegas", "singapore"),
}
