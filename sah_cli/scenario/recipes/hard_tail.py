"""The hard tail of the regular scenarios: situations of real recorded traffic that a rule-based
planner following its lane's centreline handles badly, although a careful human solves them.

The 14 regular recipes call :func:`hard_tail` once the tagged situation is laid out and before
background traffic is spawned. Each situation is drawn with its own chance and only where the
place fits (the caller's scene is left as it is otherwise):

- **blocking vehicle** (no scripted lead only): a double-parked car, a van, a bin lorry or a bus at
  a stop standing across the centreline of the ego's lane 25-65 m ahead of the ego's bumper at the
  scenario start (at least a gentle stop's distance). The expert pulls out into the same-direction
  lane on the offside, or on a street with one lane each way into the oncoming lane (gen-13), when
  the gap there is clear and comes back (its bypass); a planner that cannot change lanes waits
  behind it.
- **cut-in**: a car in a neighbour lane, a little faster than the ego, changes into the ego's lane
  2-6 m in front of its bumper 0.5-3 s into the scenario (a logged agent: it does not react in
  non-reactive runs), and in most cases then slows down (1-2 m/s^2) to turn off or look for parking.
- **stepping-out pedestrian**: a pedestrian walks out from the kerb between parked cars, away
  from crosswalks, across the road at walking speed, reaching the ego's lane when the expert ego
  is 25-40 m away, and never nearer than a firm stop (a logged pedestrian with its real velocity,
  timed on the expert's approach).
- **cyclist in the kerb lane** (gen-13): a cyclist riding ahead of the ego in its kerb lane,
  0.8-1.4 m out from the lane's kerb edge (clear of the gutter and of car doors), at 3.5-6.5 m/s.
  A logged bicycle: replayed in both the non-reactive and the reactive worlds (nuPlan's reactive
  world drops bicycles; docs/fidelity.md says why we keep them). The expert overtakes it through
  the free same-direction lane on the offside (a MOBIL change for speed, which the expert ego
  otherwise does not make); a planner that keeps to its lane follows it, or passes it inside the
  lane where the room allows.

A fifth situation belongs to one type and lives in its recipe (``regular.changing_lane``, gen-14):
the lane the route needs is a dense, slow queue for the turn, and the ego has to merge into one of
its gaps; half of its cars let the waiting ego in (``VehicleSpec.yields_to_merge``), and the expert
ego falls in beside a gap before it changes (``VehicleSpec.seeks_gap``). Its logged cars do not
react in non-reactive runs: a planner that merges elsewhere than the expert did meets cars that
leave it no room, and cars that leave the slow queue for the lane the expert vacated.

The chances and ranges are calibrated so that the pool's worst fifth holds these situations
(docs/fidelity.md, "The hard tail"); every scenario is still checked to be solved by the expert.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import shapely

from sah_cli.geometry import Array, box_corners, project_points
from sah_cli.scenario.actors import (
    REAR_FRAC,
    BypassSpec,
    CutIn,
    DriverParams,
    PedestrianSpec,
    StaticSpec,
    VehicleSpec,
    lane_limit,
    sample_driver,
)
from sah_cli.scenario.paths import follow_route
from sah_cli.scenario.recipes.common import Plan, ego_path, lane_point, side_offset, straight, vehicle_size
from sah_cli.scenario.scenario import DT, HISTORY_STEPS
from sah_cli.types import AgentType

#: chance of a lane-blocking stopped vehicle where no scripted lead drives ahead of the ego
BLOCKING_CHANCE = 0.8
#: [m] the gap from the ego's front bumper at the scenario start to the vehicle, along its route;
#: the lower end grows to a gentle stop's distance (v^2 / 4 + v) for fast egos
BLOCKING_GAP = (25.0, 65.0)
BLOCKING_SHIFT = (0.0, 0.5)  # [m] its centre's shift from the lane centreline towards the kerb
#: (kind, chance, length, width, height ranges) of the blocking vehicle
BLOCKING_KINDS = (
    ("car", 0.4, (4.3, 5.3), (1.8, 2.1), (1.4, 1.9)),
    ("van", 0.3, (5.5, 7.0), (2.1, 2.3), (2.2, 2.8)),
    ("lorry", 0.15, (8.0, 9.5), (2.4, 2.55), (3.0, 3.5)),
    ("bus", 0.15, (11.0, 12.5), (2.45, 2.55), (3.0, 3.3)),
)

#: chance of a cut-in close ahead of the ego (any regular scenario whose ego lane has a neighbour)
CUT_IN_CHANCE = 0.2
CUT_IN_START = (0.5, 3.0)  # [s] after the scenario start (the log's 2 s of history come first)
CUT_IN_GAP = (2.0, 6.0)  # [m] bumper to bumper in front of the ego that the cutter accepts
CUT_IN_FASTER = (1.0, 3.0)  # [m/s] the cutter's speed above the ego's
CUT_IN_DURATION = (2.0, 3.0)  # [s] of its lateral move
CUT_IN_SLOWS = 0.6  # chance that it then slows ...
CUT_IN_SLOW_FACTOR = (0.3, 0.55)  # ... to this fraction of the limit,
CUT_IN_SLOW_RATE = (1.0, 2.0)  # [m/s^2] its desired speed falling at this rate (a gentle slow-down)

#: chance of a pedestrian stepping out mid-block (any regular scenario with a moving ego)
STEP_OUT_CHANCE = 0.25
STEP_OUT_START = (0.5, 5.0)  # [s] after the scenario start when it steps out
STEP_OUT_SEEN = (25.0, 40.0)  # [m] the expert ego's bumper to the crossing when it enters the ego's lane
STEP_OUT_SPEED = (1.1, 1.6)  # [m/s]

#: chance of a cyclist ahead in the ego's kerb lane (where the ego starts in a kerb lane that has
#: a same-direction lane on its offside)
CYCLIST_CHANCE = 0.8
CYCLIST_GAP = (15.0, 45.0)  # [m] the ego's front bumper to the cyclist's rear at the scenario start
CYCLIST_SPEED = (3.5, 6.5)  # [m/s] (13-23 km/h)
CYCLIST_KERB = (0.8, 1.4)  # [m] the lane's kerb edge to the cyclist's centre
CYCLIST_SIZE = ((1.7, 1.9), (0.6, 0.8), (1.6, 1.9))  # [m] length, width, height ranges
CYCLIST_MAX_LIMIT = 16.0  # [m/s] no cyclist in the traffic lanes of faster roads

HISTORY_S = HISTORY_STEPS * DT  # [s] the log's history before the scenario starts


def hard_tail(plan: Plan, rng: np.random.Generator, allow_blocking: bool, allow_overtake: bool = True) -> list[Array]:
    """Maybe add each hard-tail situation to ``plan`` (in place); see the module docstring.

    Args:
        allow_blocking: whether a blocking vehicle may be placed (no scripted lead, no kerbside
            obstacle already there).
        allow_overtake: whether the ego may change lanes to overtake a cyclist (not where the
            tagged situation is the ego's own lane change).

    Returns:
        box corners ``[4, 2]`` that background traffic must keep clear of.
    """
    keep: list[Array] = []
    if allow_blocking and rng.random() < BLOCKING_CHANCE:
        keep += blocking_vehicle(plan, rng)
    if rng.random() < CUT_IN_CHANCE:
        keep += cut_in(plan, rng)
    if rng.random() < STEP_OUT_CHANCE:
        keep += stepping_out_pedestrian(plan, rng)
    if rng.random() < CYCLIST_CHANCE and allow_overtake:
        keep += kerb_lane_cyclist(plan, rng)
    return keep


def _off_crosswalks(plan: Plan, body: shapely.Polygon, margin: float) -> bool:
    return not any(cw.distance(body) <= margin for cw in plan.map.crosswalks)


def blocking_vehicle(plan: Plan, rng: np.random.Generator) -> list[Array]:
    """A stopped vehicle across the centreline of the ego's lane ahead, passed by the expert
    through the same-direction lane on the offside or, on a street with one lane each way, the
    oncoming lane (``plan.bypass``). Nothing is placed when none of three drawn points fits.

    Returns:
        box corners every 5 m along the ego's path, from half the vehicle's length past where the
        ego's bumper is at the scenario start up to the vehicle (no background car starts in
        that stretch; one may start in the 2 s of road the ego covers during the log's history);
        empty when nothing was placed.
    """
    m = plan.map
    if plan.bypass is not None:
        return []
    kind, _, len_r, wid_r, hgt_r = BLOCKING_KINDS[int(rng.choice(len(BLOCKING_KINDS),
                                                                 p=[k[1] for k in BLOCKING_KINDS]))]
    length, width, height = (float(rng.uniform(*r)) for r in (len_r, wid_r, hgt_r))
    shift = float(rng.uniform(*BLOCKING_SHIFT))
    path, start = ego_path(plan)
    nearside = 1.0 if m.left_hand else -1.0
    # the gap from the ego's front bumper at the scenario start (after the log's history) to the
    # vehicle's rear: at least a gentle stop (2 m/s^2 after 1 s) from the ego's speed
    v = plan.vehicles[0].speed
    start += v * HISTORY_S + plan.vehicles[0].length * (1.0 - REAR_FRAC) + length / 2
    lo = max(BLOCKING_GAP[0], v * v / 4.0 + v)
    for ahead in rng.uniform(lo, lo + BLOCKING_GAP[1] - BLOCKING_GAP[0], size=3):
        target = start + float(ahead)
        if target + length / 2 > path.length:
            continue
        lane_id = path.lanes[int(path.lane_pos[np.searchsorted(path.s, target)])]
        ln = m.lanes[lane_id]
        # the pass goes through the same-direction lane on the offside or, on a street with one
        # lane each way, through the oncoming lane
        offside = ln.right if m.left_hand else ln.left
        kerb_side = ln.left if m.left_hand else ln.right
        side_lane = offside if offside is not None else (ln.oncoming if kerb_side is None else None)
        s_in = target - path.lane_start[lane_id]
        if ln.is_connector or side_lane is None:
            continue
        # room to pull out before it and to come back after it inside the lane
        if s_in - length / 2 < 20.0 or s_in + length / 2 > ln.length - 45.0:
            continue
        if not straight(ln, s_in - length, s_in + length) or not straight(m.lanes[side_lane], 0.0, 1e9, 0.5):
            continue
        x, y, h = lane_point(m, lane_id, s_in, nearside * shift)
        corners = box_corners(x, y, h, length, width)
        if not _off_crosswalks(plan, shapely.Polygon(corners), 6.0):
            continue
        plan.statics.append(StaticSpec(x, y, h, length, width, height, AgentType.VEHICLE))
        off = side_offset(m, lane_id, [corners], toward_left=not m.left_hand)
        plan.bypass = BypassSpec(obstacles=(len(plan.statics) - 1,), offset=off, side_lanes=(side_lane,))
        plan.meta["hard_tail_blocking"] = {"kind": kind, "ahead_m": round(float(ahead), 1),
                                           "length_m": round(length, 1), "shift_m": round(shift, 2),
                                           "pass": "neighbour" if offside is not None else "oncoming"}
        s = np.arange(start, target, 5.0)
        xy, hs = path.point(s), path.heading_at(s)
        return [box_corners(float(p[0]), float(p[1]), float(a), 7.0, 2.5) for p, a in zip(xy, hs)]
    return []


def cut_in(plan: Plan, rng: np.random.Generator) -> list[Array]:
    """A car beside the ego, a little faster, that changes into the ego's lane close in front of it
    (a :class:`~sah_cli.scenario.actors.CutIn`). Nothing is added where the ego stands, its lane
    has no neighbour running on for 60 m, or a scripted lead is less than 20 m ahead.

    Returns:
        box corners around the cutter and 30 m ahead of it in its lane (kept clear of traffic).
    """
    m = plan.map
    ego = plan.vehicles[0]
    ln = m.lanes[ego.lane]
    side = int(rng.integers(2))
    start_t = float(rng.uniform(*CUT_IN_START))
    min_gap = float(rng.uniform(*CUT_IN_GAP))
    faster = float(rng.uniform(*CUT_IN_FASTER))
    duration = float(rng.uniform(*CUT_IN_DURATION))
    slow = float(rng.uniform(*CUT_IN_SLOW_FACTOR)) if rng.random() < CUT_IN_SLOWS else None
    slow_rate = float(rng.uniform(*CUT_IN_SLOW_RATE))
    params = sample_driver(rng)
    length, width, height = vehicle_size(rng)
    lead_ahead = [v.s - ego.s for v in plan.vehicles[1:] if v.lane == ego.lane and v.s > ego.s]
    nbs = [nb for nb in ((ln.left, ln.right) if side == 0 else (ln.right, ln.left)) if nb is not None]
    if ego.speed < 3.0 or ln.is_connector or not nbs or min(lead_ahead, default=1e9) < 20.0:
        return []
    nb = nbs[0]
    nbl = m.lanes[nb]
    x, y, h = lane_point(m, ego.lane, ego.s)
    s_nb = float(project_points(nbl.centerline, nbl.s, np.array([[x, y]]))[0][0])
    # the cutter's rear bumper starts level with the ego's front bumper, up to 4 m ahead
    ego_front = ego.length * (1.0 - REAR_FRAC)
    s_c = s_nb + ego_front + float(rng.uniform(0.0, 4.0)) + REAR_FRAC * length
    if ln.length - ego.s < 70.0 or nbl.length - s_c < 60.0 or s_c < 0.0:
        return []
    try:
        follow_route(m, nb, ego.route, 0.0)
        follow_route(m, ego.lane, ego.route, 0.0)
    except ValueError:
        return []
    limit = lane_limit(nbl)
    speed = ego.speed + faster
    params = dataclasses.replace(params, speed_factor=float(speed / limit), speed_lane_changes=False)
    plan.vehicles.append(VehicleSpec(
        route=list(ego.route), lane=nb, s=s_c, speed=speed, params=params, length=length, width=width,
        height=height, lane_changes=False,
        cut_in=CutIn(time=HISTORY_S + start_t, lane=ego.lane, min_gap=min_gap, duration=duration,
                     speed_factor=slow, slow_rate=slow_rate, deadline=HISTORY_S + start_t + 4.0)))
    plan.meta["hard_tail_cut_in"] = {"at_s": round(start_t, 1), "gap_m": round(min_gap, 1),
                                     "slows_to": None if slow is None else round(slow, 2)}
    return _lane_boxes(m, nb, s_c - 8.0, s_c + 30.0)


def _carriageway(m, lane_id: int) -> tuple[float, float]:
    """Lateral distances [m] from ``lane_id``'s centreline to the nearside kerb and to the far
    kerb across the road (its own direction's offside lanes, then the oncoming road)."""
    ln = m.lanes[lane_id]
    near = ln.width / 2
    cur = ln
    while (nxt := (cur.left if m.left_hand else cur.right)) is not None:
        cur = m.lanes[nxt]
        near += cur.width
    far = ln.width / 2
    cur = ln
    while (nxt := (cur.right if m.left_hand else cur.left)) is not None:
        cur = m.lanes[nxt]
        far += cur.width
    if cur.oncoming is not None:
        onc = m.lanes[cur.oncoming]
        far += onc.width
        # the oncoming road's nearside lanes lie further away from us
        while (nxt := (onc.left if m.left_hand else onc.right)) is not None:
            onc = m.lanes[nxt]
            far += onc.width
    return near, far


def stepping_out_pedestrian(plan: Plan, rng: np.random.Generator) -> list[Array]:
    """A pedestrian who steps out from the nearside kerb, between two parked cars, 0.5-5 s into the
    scenario and walks across the road ahead of the ego, entering the ego's lane when the expert
    (on its free approach) is 25-40 m away, and never nearer than a firm stop at its desired speed
    (3 m/s^2 after 1 s). Nothing is added for a standing ego, on another roadblock than the ego's
    start, near junctions or crosswalks, or where the parked cars would not fit off the road.

    Returns:
        box corners of the parked cars and the walk (kept clear of traffic spawns).
    """
    m = plan.map
    ego = plan.vehicles[0]
    t_step = HISTORY_S + float(rng.uniform(*STEP_OUT_START))
    seen = float(rng.uniform(*STEP_OUT_SEEN))
    speed = float(rng.uniform(*STEP_OUT_SPEED))
    cars = [vehicle_size(rng) for _ in range(2)]
    if ego.speed < 3.0:
        return []
    ln = m.lanes[ego.lane]
    near, far = _carriageway(m, ego.lane)
    limit = lane_limit(ln)
    v_des = ego.params.speed_factor * limit
    seen = max(seen, v_des * v_des / 6.0 + v_des)
    t_enter = t_step + (near - ln.width / 2 + 1.2) / speed
    ahead = distance_in(t_enter, ego.speed, v_des, ego.params.a_max) + ego.length * (1.0 - REAR_FRAC) + seen
    path, start = ego_path(plan)
    target = start + ahead
    if target > path.length - 5.0:
        return []
    lane_id = path.lanes[int(path.lane_pos[np.searchsorted(path.s, target)])]
    ln = m.lanes[lane_id]
    s_in = target - path.lane_start[lane_id]
    if (ln.roadblock != m.lanes[ego.lane].roadblock or s_in < 15.0 or s_in > ln.length - 15.0
            or not straight(ln, s_in - 10, s_in + 10)):
        return []
    side = 1.0 if m.left_hand else -1.0  # the nearside, as a lateral sign
    x0, y0, h = lane_point(m, lane_id, s_in, side * (near + 1.2))
    x1, y1, _ = lane_point(m, lane_id, s_in, -side * (far + 1.5))
    walk = shapely.LineString([(x0, y0), (x1, y1)])
    if not _off_crosswalks(plan, walk, 8.0):
        return []
    # the parked cars it steps out between, off the road along the kerb
    statics = []
    for k, (length, width, height) in enumerate(cars):
        ds = (length / 2 + 0.6) * (1 if k else -1)
        cx, cy, ch = lane_point(m, lane_id, s_in + ds, side * (near + width / 2 + 0.5))
        body = box_corners(cx, cy, ch, length, width)
        if not _clear_of_lanes(m, body):
            return []
        statics.append(StaticSpec(cx, cy, ch, length, width, height, AgentType.VEHICLE))
    plan.statics += statics
    plan.pedestrians.append(PedestrianSpec(start=np.array([x0, y0]), end=np.array([x1, y1]), speed=speed,
                                           start_time=t_step))
    plan.meta["hard_tail_step_out"] = {"at_s": round(t_step - HISTORY_S, 1), "seen_m": round(seen, 1),
                                       "speed_mps": round(speed, 2)}
    keep = [box_corners(st.x, st.y, st.yaw, st.length + 2, st.width + 1) for st in statics]
    mid = 0.5 * np.array([x0 + x1, y0 + y1])
    keep.append(box_corners(float(mid[0]), float(mid[1]), h + np.pi / 2, float(walk.length), 6.0))
    return keep


def distance_in(t: float, v: float, v_max: float, a: float) -> float:
    """Metres driven in ``t`` seconds from speed ``v``, accelerating at ``a`` up to ``v_max`` (or
    keeping ``v`` when it is above ``v_max``)."""
    v_max = max(v_max, v)
    t_acc = min((v_max - v) / a, t) if a > 0 else 0.0
    return float(v * t_acc + 0.5 * a * t_acc**2 + v_max * (t - t_acc))


def _lane_boxes(m, lane: int, s0: float, s1: float) -> list[Array]:
    """7 x 2.5 m box corners ``[4, 2]`` every 5 m along ``lane`` from arc length ``s0`` to ``s1``
    (a stretch that background traffic must not spawn in)."""
    return [box_corners(*lane_point(m, lane, float(s)), 7.0, 2.5) for s in np.arange(s0, s1, 5.0)]


def _clear_of_lanes(m, body: Array) -> bool:
    """Whether a box ``[4, 2]`` stays off every lane polygon (parked beside the road)."""
    poly = shapely.Polygon(body)
    return not any(m.lanes[lid].polygon.intersects(poly) for lid in m.lanes_in_box(*poly.bounds))



def kerb_lane_cyclist(plan: Plan, rng: np.random.Generator) -> list[Array]:
    """A cyclist riding ahead of the ego in its kerb lane (a :class:`VehicleSpec` of type BICYCLE
    with a constant kerbside offset; see the module docstring); the ego then may change lanes for
    speed to overtake it. Nothing is added for a standing ego, an ego outside the kerb lane or in
    a lane without a same-direction offside neighbour, on roads faster than
    :data:`CYCLIST_MAX_LIMIT`, with a scripted lead within 60 m, a bypass or a kerbside obstacle already laid out, where
    the cyclist's lane ends within 60 m of where it starts, or where the route does not go on
    from both the kerb lane and the offside lane.

    Returns:
        box corners around the cyclist's start and 20 m ahead of it (kept clear of traffic spawns).
    """
    m = plan.map
    ego = plan.vehicles[0]
    ln = m.lanes[ego.lane]
    gap = float(rng.uniform(*CYCLIST_GAP))
    speed = float(rng.uniform(*CYCLIST_SPEED))
    kerb = float(rng.uniform(*CYCLIST_KERB))
    length, width, height = (float(rng.uniform(*r)) for r in CYCLIST_SIZE)
    nearside = ln.left if m.left_hand else ln.right
    offside = ln.right if m.left_hand else ln.left
    lead_ahead = [v.s - ego.s for v in plan.vehicles[1:] if v.lane == ego.lane and v.s > ego.s]
    if (ego.speed < 3.0 or ln.is_connector or nearside is not None or offside is None
            or lane_limit(ln) > CYCLIST_MAX_LIMIT
            or plan.bypass is not None or any(st.nudge for st in plan.statics)
            or min(lead_ahead, default=1e9) < 60.0):
        return []
    # where it is at the log start: the gap at the scenario start plus what the ego gains on it
    # over the log's history
    ego_front = ego.length * (1.0 - REAR_FRAC)
    s_c = ego.s + ego_front + gap + max(ego.speed - speed, 0.0) * HISTORY_S + REAR_FRAC * length
    if ln.length - s_c < 60.0:
        return []
    # both the cyclist (in the ego's lane) and the overtaking ego (in the offside lane) must be
    # able to go on along the route past the end of this lane
    for lane_id in (ego.lane, offside):
        try:
            lanes, kind = follow_route(m, lane_id, ego.route, 0.0)
        except ValueError:
            return []
        if len(lanes) < 2 and kind != "exit":
            return []
    limit = lane_limit(ln)
    params = DriverParams(speed_factor=speed / limit, headway=1.0, a_max=0.8, b_comf=1.5, s0=1.5,
                          politeness=0.0, speed_lane_changes=False)
    lateral = (1.0 if m.left_hand else -1.0) * (ln.width / 2 - kerb)
    plan.vehicles.append(VehicleSpec(
        route=list(ego.route), lane=ego.lane, s=s_c, speed=speed, params=params, length=length,
        width=width, height=height, lane_changes=False, agent_type=AgentType.BICYCLE, lateral=lateral))
    ego.overtakes = True
    plan.meta["hard_tail_cyclist"] = {"gap_m": round(gap, 1), "speed_mps": round(speed, 2),
                                      "kerb_m": round(kerb, 2), "offset_m": round(abs(lateral), 2)}
    return _lane_boxes(m, ego.lane, s_c - 6.0, s_c + 20.0)
