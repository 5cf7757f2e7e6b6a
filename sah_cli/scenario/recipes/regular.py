"""Recipes for the 14 regular nuPlan scenario types (15 s each, background traffic everywhere).

Each recipe draws the tagged situation from ``rng`` on a town and returns a :class:`Plan`; it
raises :class:`RecipeRejected` when the drawn place does not fit (the caller redraws).
"""

from __future__ import annotations

import numpy as np

from sah_cli.scenario.actors import PedestrianSpec, StaticSpec, VehicleSpec, sample_driver
from sah_cli.scenario.recipes.hard_tail import hard_tail
from sah_cli.scenario.recipes.common import (
    Plan,
    RecipeRejected,
    approach_lanes,
    crosswalk_crossing,
    ego_box,
    ego_spec,
    green_at,
    junction_pedestrians,
    kerbside_obstacle,
    lane_point,
    lanes_where,
    route_from,
    spawn_traffic,
    town_map,
    traffic_lanes,
    vehicle_size,
)
from sah_cli.types import AgentType, TurnKind

DURATION = 15.0
ROUTE_LEN = 700.0
#: changing_lane (gen-14): chance that the lane the route needs carries dense traffic, with these
#: rear-axle gaps [m] (5-15 m bumper to bumper for the generator's 4.5-5.3 m cars) instead of the
#: 30-70 m of the other lanes (docs/fidelity.md, "The hard tail")
DENSE_MERGE_CHANCE = 0.5
DENSE_MERGE_GAP = (10.0, 20.0)
#: chance that a car of the dense lane lets the waiting ego in (opens a gap behind the ego's
#: position); the others keep their headway
MERGE_COURTESY = 0.5


def _pick(rng: np.random.Generator, items: list):
    if not items:
        raise RecipeRejected("no place in this town fits the recipe")
    return items[int(rng.integers(len(items)))]


def _with_traffic(plan: Plan, rng: np.random.Generator, gap=(18.0, 60.0), extra_boxes=(), radius=110.0,
                  blocking: bool = True, dense_lanes: tuple[int, ...] = (), dense_gap=None, **kw) -> Plan:
    """Background traffic with rear-axle gaps ``gap`` on every lane within ``radius`` of the ego,
    after the kerbside obstacle and the hard tail; ``dense_lanes`` get ``dense_gap`` instead
    (spawned first, so the other lanes' cars keep clear of them)."""
    ego = plan.vehicles[0]
    x, y, h = lane_point(plan.map, ego.lane, ego.s)
    # a kerbside obstacle only where no scripted lead or queue drives ahead of the ego; then
    # the hard tail (a lane-blocking vehicle in the same place, a cut-in, a pedestrian stepping out,
    # a cyclist in the kerb lane)
    no_lead = len(plan.vehicles) == 1
    keep_clear = kerbside_obstacle(plan, rng) if no_lead else []
    keep_clear += hard_tail(plan, rng, allow_blocking=blocking and no_lead and not keep_clear,
                            allow_overtake=blocking)
    boxes = [ego_box(x, y, h, grow=2.0), *extra_boxes, *keep_clear]
    for v in plan.vehicles[1:]:
        vx, vy, vh = lane_point(plan.map, v.lane, v.s)
        boxes.append(ego_box(vx, vy, vh, grow=1.5))
    for st in plan.statics:
        from sah_cli.geometry import box_corners
        boxes.append(box_corners(st.x, st.y, st.yaw, st.length + 3, st.width + 2))
    lanes = None
    if dense_lanes:
        dense = spawn_traffic(plan.map, rng, np.array([x, y]), radius, dense_gap, boxes, lanes=list(dense_lanes),
                              **kw)
        for v in dense:
            v.yields_to_merge = bool(rng.random() < MERGE_COURTESY)
            vx, vy, vh = lane_point(plan.map, v.lane, v.s)
            boxes.append(ego_box(vx, vy, vh, grow=1.5))
        plan.vehicles += dense
        lanes = traffic_lanes(plan.map, np.array([x, y]), radius, bool(kw.get("allow_connectors")), dense_lanes)
    plan.vehicles += spawn_traffic(plan.map, rng, np.array([x, y]), radius, gap, boxes, lanes=lanes, **kw)
    plan.pedestrians += junction_pedestrians(plan, rng)
    return plan


def _junction_start(rng, town, turn: TurnKind, moving: bool) -> Plan:
    m = town_map(town, int(rng.integers(1 << 30)))
    lane, conn = _pick(rng, approach_lanes(m, turn, min_length=50.0))
    ln = m.lanes[lane]
    route = route_from(m, lane, ROUTE_LEN, rng, via=conn)
    if moving:
        s = ln.length - float(rng.uniform(35.0, 55.0))
        speed = float(rng.uniform(5.0, 8.0))
        t_green = float(rng.uniform(-6.0, 0.0))
    else:
        s = ln.length - 4.049 - float(rng.uniform(1.0, 2.0))
        speed = 0.0
        t_green = float(rng.uniform(-1.0, 2.5))
    plan = Plan(town=town, map=m, duration_s=DURATION, vehicles=[ego_spec(m, lane, s, speed, route, rng)])
    jn = m.lanes[conn].intersection
    plan.light_programs = green_at(m.light_programs, jn, m.lanes[conn].light_group, t_green)
    plan.meta = {"junction": jn, "turn": turn.name.lower()}
    return _with_traffic(plan, rng)


def starting_left_turn(rng, town):
    return _junction_start(rng, town, TurnKind.LEFT, moving=False)


def starting_right_turn(rng, town):
    return _junction_start(rng, town, TurnKind.RIGHT, moving=False)


def starting_straight_traffic_light_intersection_traversal(rng, town):
    return _junction_start(rng, town, TurnKind.STRAIGHT, moving=bool(rng.random() < 0.5))


def _lead_plan(rng, town, gap=(18.0, 32.0), lead_speed_factor=None, lead_long=False, min_len=120.0,
               lanes_pred=None) -> Plan:
    m = town_map(town, int(rng.integers(1 << 30)))
    cands = lanes_where(m, lambda ln: not ln.is_connector and ln.length > min_len and (lanes_pred is None or
                                                                                          lanes_pred(ln)))
    lane = _pick(rng, cands)
    ln = m.lanes[lane]
    s = float(rng.uniform(5.0, 25.0))
    speed = float(ln.speed_limit * rng.uniform(0.6, 0.85))
    route = route_from(m, lane, ROUTE_LEN, rng)
    plan = Plan(town=town, map=m, duration_s=DURATION, vehicles=[ego_spec(m, lane, s, speed, route, rng)])
    d = float(rng.uniform(*gap)) + (8.0 if lead_long else 0.0)
    length, width, height = vehicle_size(rng, long=lead_long)
    params = sample_driver(rng)
    if lead_speed_factor is not None:
        import dataclasses
        params = dataclasses.replace(params, speed_factor=float(rng.uniform(*lead_speed_factor)),
                                     speed_lane_changes=False)
    lead = VehicleSpec(route=route, lane=lane, s=s + d, speed=speed, params=params, length=length, width=width,
                       height=height, lane_changes=False)
    plan.vehicles.append(lead)
    plan.meta = {"lead_gap_m": round(d, 1)}
    return plan


def stopping_with_lead(rng, town):
    # the lead and the ego approach a junction whose light turns red: both stop
    m = town_map(town, int(rng.integers(1 << 30)))
    lane, conn = _pick(rng, approach_lanes(m, TurnKind.STRAIGHT, min_length=90.0))
    ln = m.lanes[lane]
    s = ln.length - float(rng.uniform(75.0, 88.0))
    speed = float(ln.speed_limit * rng.uniform(0.65, 0.85))
    route = route_from(m, lane, ROUTE_LEN, rng, via=conn)
    plan = Plan(town=town, map=m, duration_s=DURATION, vehicles=[ego_spec(m, lane, s, speed, route, rng)])
    d = float(rng.uniform(18.0, 28.0))
    length, width, height = vehicle_size(rng)
    plan.vehicles.append(VehicleSpec(route=route, lane=lane, s=s + d, speed=speed, params=sample_driver(rng),
                                     length=length, width=width, height=height, lane_changes=False))
    jn, grp = m.lanes[conn].intersection, m.lanes[conn].light_group
    prog = m.light_programs[jn]
    # make the light go red (after yellow) about 1-3 s into the log, and stay red for the scenario
    green_len = prog.green_s[[g for g, ph in enumerate(prog.phases) if grp in ph][0]]
    t_green = -float(green_len) - prog.yellow_s + float(rng.uniform(1.0, 3.0)) - 2.0
    plan.light_programs = green_at(m.light_programs, jn, grp, t_green)
    plan.meta = {"lead_gap_m": round(d, 1), "junction": jn}
    return _with_traffic(plan, rng)


def high_lateral_acceleration(rng, town):
    m = town_map(town, int(rng.integers(1 << 30)))
    # a bend or an unsignalised corner with curvature well above 0.01 1/m
    cands = []
    for lid in sorted(m.lanes):
        ln = m.lanes[lid]
        if ln.is_connector or ln.length < 60:
            continue
        for succ in ln.successors:
            sl = m.lanes[succ]
            k = np.abs(np.gradient(np.unwrap(sl.headings), sl.s + 1e-9 * np.arange(len(sl.s)))).max()
            if sl.light_group is None and sl.length > 10 and sl.turn != TurnKind.STRAIGHT and k > 0.03:
                cands.append((lid, succ))
        hh = np.unwrap(ln.headings)
        if abs(hh.max() - hh.min()) > 0.5:
            cands.append((lid, None))
    lane, conn = _pick(rng, cands)
    ln = m.lanes[lane]
    route = route_from(m, lane, ROUTE_LEN, rng, via=conn)
    s = float(rng.uniform(0.0, max(ln.length - 70.0, 1.0))) if conn is not None else float(rng.uniform(0, 10))
    plan = Plan(town=town, map=m, duration_s=DURATION,
                vehicles=[ego_spec(m, lane, s, float(ln.speed_limit * rng.uniform(0.7, 0.9)), route, rng)])
    plan.vehicles[0].params = type(plan.vehicles[0].params)(**{**plan.vehicles[0].params.__dict__,
                                                              "lat_acc_max": float(rng.uniform(2.1, 2.4))})
    plan.meta = {"bend": conn is None}
    return _with_traffic(plan, rng, gap=(35.0, 80.0))


def high_magnitude_speed(rng, town):
    m = town_map(town, int(rng.integers(1 << 30)))
    vmax = max(ln.speed_limit for ln in m.lanes.values())
    lane, conn = _pick(rng, [(lid, c) for lid, c in approach_lanes(m, TurnKind.STRAIGHT, 150.0)
                             if m.lanes[lid].speed_limit >= vmax - 2.5])
    ln = m.lanes[lane]
    s = float(rng.uniform(0.0, ln.length - 140.0))
    route = route_from(m, lane, ROUTE_LEN, rng, via=conn)
    plan = Plan(town=town, map=m, duration_s=DURATION,
                vehicles=[ego_spec(m, lane, s, float(ln.speed_limit * rng.uniform(0.85, 0.95)), route, rng)])
    # green for the ego's arrival at the junction ahead
    t_arrive = (ln.length - s) / ln.speed_limit - 2.0
    jn = m.lanes[conn].intersection
    plan.light_programs = green_at(m.light_programs, jn, m.lanes[conn].light_group, t_arrive - 5.0)
    return _with_traffic(plan, rng, gap=(40.0, 90.0))


def low_magnitude_speed(rng, town):
    plan = _lead_plan(rng, town, gap=(10.0, 16.0), lead_speed_factor=(0.18, 0.3))
    plan.vehicles[1].speed = plan.vehicles[0].speed = float(rng.uniform(2.0, 3.5))
    return _with_traffic(plan, rng)


def traversing_pickup_dropoff(rng, town):
    m = town_map(town, int(rng.integers(1 << 30)))
    if not m.carparks:
        raise RecipeRejected("no pick-up/drop-off bay in this town")
    bay = m.carparks[int(rng.integers(len(m.carparks)))]
    c = np.array(bay.centroid.coords[0])
    lane = m.lane_at(c, None, max_dist=6.0)
    if lane is None:
        raise RecipeRejected("bay without a lane")
    # the lane next to the bay that drives along it
    ln = m.lanes[lane]
    from sah_cli.geometry import project_points
    s_bay, _ = project_points(ln.centerline, ln.s, c[None])
    s = float(s_bay[0] - rng.uniform(55.0, 75.0))
    if s < 0:
        raise RecipeRejected("bay too close to the lane start")
    route = route_from(m, lane, ROUTE_LEN, rng)
    plan = Plan(town=town, map=m, duration_s=DURATION,
                vehicles=[ego_spec(m, lane, s, float(ln.speed_limit * rng.uniform(0.5, 0.7)), route, rng)])
    # parked cars in the bay
    coords = np.array(bay.exterior.coords)
    for _ in range(int(rng.integers(1, 4))):
        sp = float(s_bay[0] + rng.uniform(-25, 25))
        x, y, h = lane_point(m, lane, sp)
        side = 1.0 if m.left_hand else -1.0
        off = side * (ln.width / 2 + 1.6)
        length, width, height = vehicle_size(rng)
        st = StaticSpec(x - np.sin(h) * off, y + np.cos(h) * off, h, length, width, height, AgentType.VEHICLE)
        if all(np.hypot(st.x - o.x, st.y - o.y) > 7.0 for o in plan.statics):
            plan.statics.append(st)
    del coords
    plan.meta = {"bay_stopped_vehicles": len(plan.statics)}
    return _with_traffic(plan, rng)


def waiting_for_pedestrian_to_cross(rng, town):
    m = town_map(town, int(rng.integers(1 << 30)))
    cands = []
    for k, cw in enumerate(m.crosswalks):
        c = np.array(cw.centroid.coords[0])
        for lid in m.lanes_containing(c) or m.lanes_near(c, 2.0):
            if not m.lanes[lid].is_connector:
                cands.append((k, lid))
    k, lane = _pick(rng, cands)
    cw = m.crosswalks[k]
    ln = m.lanes[lane]
    from sah_cli.geometry import project_points
    c = np.array(cw.centroid.coords[0])
    s_cw, _ = project_points(ln.centerline, ln.s, c[None])
    dist = float(rng.uniform(30.0, 45.0))
    if s_cw[0] - dist < 0:
        raise RecipeRejected("crosswalk too close to the lane start")
    speed = float(ln.speed_limit * rng.uniform(0.5, 0.7))
    route = route_from(m, lane, ROUTE_LEN, rng)
    plan = Plan(town=town, map=m, duration_s=DURATION,
                vehicles=[ego_spec(m, lane, s_cw[0] - dist, speed, route, rng)])
    # the pedestrian walks across the whole road along the crosswalk's long axis
    _, axis, half = crosswalk_crossing(cw)
    sgn = 1.0 if rng.random() < 0.5 else -1.0
    start, end = c - sgn * axis * half, c + sgn * axis * half
    plan.pedestrians.append(PedestrianSpec(start=start, end=end, speed=float(rng.uniform(1.1, 1.5)),
                                           start_time=float(rng.uniform(0.5, 2.0))))
    plan.meta = {"crosswalk": k}
    keep_clear = np.array(cw.buffer(3.0).envelope.exterior.coords)[:4]
    return _with_traffic(plan, rng, gap=(30.0, 80.0), extra_boxes=[keep_clear])


def behind_long_vehicle(rng, town):
    plan = _lead_plan(rng, town, gap=(10.0, 20.0), lead_long=True)
    return _with_traffic(plan, rng)


def stationary_in_traffic(rng, town):
    m = town_map(town, int(rng.integers(1 << 30)))
    lane, conn = _pick(rng, approach_lanes(m, TurnKind.STRAIGHT, min_length=80.0))
    ln = m.lanes[lane]
    route = route_from(m, lane, ROUTE_LEN, rng, via=conn)
    n_ahead = int(rng.integers(2, 5))
    pos = ln.length - 2.0
    queue = []
    for _ in range(n_ahead):
        length, width, height = vehicle_size(rng)
        pos -= length * 0.78 + 0.5
        queue.append(VehicleSpec(route=route, lane=lane, s=pos, speed=0.0, params=sample_driver(rng), length=length,
                                 width=width, height=height, lane_changes=False))
        pos -= length * 0.22 + float(rng.uniform(2.0, 3.5))
    ego_s = pos - 4.049
    if ego_s < 5:
        raise RecipeRejected("queue does not fit the lane")
    plan = Plan(town=town, map=m, duration_s=DURATION, vehicles=[ego_spec(m, lane, ego_s, 0.0, route, rng)])
    plan.vehicles += queue
    jn = m.lanes[conn].intersection
    plan.light_programs = green_at(m.light_programs, jn, m.lanes[conn].light_group, float(rng.uniform(8.0, 20.0)))
    plan.meta = {"queue_length": n_ahead}
    return _with_traffic(plan, rng)


def near_multiple_vehicles(rng, town):
    plan = _lead_plan(rng, town, gap=(14.0, 24.0), lanes_pred=lambda ln: ln.left is not None or ln.right is not None)
    return _with_traffic(plan, rng, gap=(12.0, 24.0), radius=80.0)


def changing_lane(rng, town):
    m = town_map(town, int(rng.integers(1 << 30)))
    cands = []
    for lid in sorted(m.lanes):
        ln = m.lanes[lid]
        if ln.is_connector or ln.length < 110:
            continue
        for nb in (ln.left, ln.right):
            if nb is None:
                continue
            # a connector reachable only from the neighbour lane: the route forces the lane change
            own = {m.lanes[c].roadblock for c in ln.successors}
            for c in m.lanes[nb].successors:
                if m.lanes[c].roadblock not in own and m.lanes[c].light_group is not None:
                    cands.append((lid, nb, c))
    lane, nb, conn = _pick(rng, cands)
    ln = m.lanes[lane]
    route = route_from(m, nb, ROUTE_LEN, rng, via=conn)
    s = float(rng.uniform(5.0, max(ln.length - 100.0, 6.0)))
    plan = Plan(town=town, map=m, duration_s=DURATION,
                vehicles=[ego_spec(m, lane, s, float(ln.speed_limit * rng.uniform(0.6, 0.8)), route, rng)])
    plan.vehicles[0].route[0] = ln.roadblock
    jn = m.lanes[conn].intersection
    plan.light_programs = green_at(m.light_programs, jn, m.lanes[conn].light_group, float(rng.uniform(4.0, 9.0)))
    # the hard tail (gen-14): the lane the route needs is often a queue for the turn, and the ego
    # has to merge into one of its gaps (the expert's mandatory merge takes 0.6 x its headways)
    dense = bool(rng.random() < DENSE_MERGE_CHANCE)
    plan.meta = {"junction": jn, "dense_target_lane": dense}
    plan.vehicles[0].seeks_gap = dense
    # (no lane-blocking vehicle: the expert's pass of it would replace the tagged lane change)
    return _with_traffic(plan, rng, gap=(30.0, 70.0), blocking=False,
                         dense_lanes=(nb,) if dense else (), dense_gap=DENSE_MERGE_GAP)


def following_lane_with_lead(rng, town):
    plan = _lead_plan(rng, town, gap=(16.0, 30.0), lead_speed_factor=(0.8, 0.95))
    return _with_traffic(plan, rng)


RECIPES = {
    "starting_left_turn": starting_left_turn,
    "starting_right_turn": starting_right_turn,
    "starting_straight_traffic_light_intersection_traversal": starting_straight_traffic_light_intersection_traversal,
    "stopping_with_lead": stopping_with_lead,
    "high_lateral_acceleration": high_lateral_acceleration,
    "high_magnitude_speed": high_magnitude_speed,
    "low_magnitude_speed": low_magnitude_speed,
    "traversing_pickup_dropoff": traversing_pickup_dropoff,
    "waiting_for_pedestrian_to_cross": waiting_for_pedestrian_to_cross,
    "behind_long_vehicle": behind_long_vehicle,
    "stationary_in_traffic": stationary_in_traffic,
    "near_multiple_vehicles": near_multiple_vehicles,
    "changing_lane": changing_lane,
    "following_lane_with_lead": following_lane_with_lead,
}

#: Towns each regular type is drawn from (nuPlan's cities; PUDO bays exist only in Las Vegas).
TOWN_CHOICES = {name: ("boston", "pittsburgh", "las_vegas", "singapore") for name in RECIPES}
TOWN_CHOICES["traversing_pickup_dropoff"] = ("las_vegas",)
TOWN_CHOICES["high_lateral_acceleration"] = ("pittsburgh", "singapore")
TOWN_CHOICES["high_magnitude_speed"] = ("las_vegas", "singapore")
TOWN_CHOICES["near_multiple_vehicles"] = ("las_vegas", "singapore", "boston")
TOWN_CHOICES["changing_lane"] = ("las_vegas", "singapore", "boston")
