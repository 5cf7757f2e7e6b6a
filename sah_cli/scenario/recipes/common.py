"""Building blocks shared by the scenario recipes: towns, ego set-up, traffic, lights, assembly, checks."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import shapely

from sah_cli.geometry import Array, box_corners, boxes_overlap, project_points
from sah_cli.map.model import LightProgram, RoadMap
from sah_cli.map.towns import build_town
from sah_cli.scenario.actors import (
    CENTER_FRAC,
    PACIFICA,
    BypassSpec,
    PedestrianSpec,
    StaticSpec,
    VehicleSpec,
    WorldLog,
    lane_limit,
    sample_driver,
)
from sah_cli.scenario.driver import simulate
from sah_cli.scenario.paths import build_path, follow_route, random_route
from sah_cli.scenario.scenario import DT, HISTORY_STEPS, AgentTracks, Scenario
from sah_cli.types import AgentType, Behavior, LightState, StateIdx, TurnKind

TOWN_SEEDS = 3  # town instances per city; a scenario uses town seed ``seed % TOWN_SEEDS``
EGO_REAR_TO_CENTER = PACIFICA["length"] * CENTER_FRAC


class RecipeRejected(Exception):
    """The sampled layout does not work (no fitting road, the expert fails); try another seed."""


def town_map(town: str, seed: int) -> RoadMap:
    """The town a recipe draws from ``seed`` (one of ``TOWN_SEEDS`` variants per town, cached)."""
    return _town(town, seed % TOWN_SEEDS)


@lru_cache(maxsize=16)
def _town(town: str, variant: int) -> RoadMap:
    return build_town(town, variant)


@dataclass
class Plan:
    """What a recipe lays out; :func:`realise` simulates and assembles it into a Scenario."""

    town: str
    map: RoadMap
    duration_s: float
    vehicles: list[VehicleSpec]  # vehicles[0] is the ego
    statics: list[StaticSpec] = field(default_factory=list)
    pedestrians: list[PedestrianSpec] = field(default_factory=list)
    bypass: BypassSpec | None = None
    light_programs: dict[int, LightProgram] | None = None
    agent_behavior: Behavior = Behavior.DEFAULT
    long_tail: bool = False
    goal_lanes: tuple[int, ...] = ()
    reference_lanes: tuple[int, ...] = ()  # long-tail: the route centerline for the progress reference
    reference_start: Array | None = None
    obstacle_points: Array | None = None
    meta: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------- map helpers
def lanes_where(road_map: RoadMap, pred) -> list[int]:
    return [lid for lid in sorted(road_map.lanes) if pred(road_map.lanes[lid])]


def approach_lanes(road_map: RoadMap, turn: TurnKind, min_length: float = 60.0) -> list[tuple[int, int]]:
    """(lane, connector) pairs where the lane ends at a signalised connector of kind ``turn``."""
    out = []
    for lid in sorted(road_map.lanes):
        lane = road_map.lanes[lid]
        if lane.is_connector or lane.length < min_length:
            continue
        for c in lane.successors:
            cl = road_map.lanes[c]
            if cl.turn == turn and cl.light_group is not None:
                out.append((lid, c))
    return out


def green_at(programs: dict[int, LightProgram], junction: int, group: int, t_green: float,
             ) -> dict[int, LightProgram]:
    """Programs with ``junction`` shifted so that ``group`` turns green at log time ``t_green``."""
    prog = programs[junction]
    start = 0.0
    for groups, green in zip(prog.phases, prog.green_s):
        if group in groups:
            break
        start += green + prog.yellow_s + prog.all_red_s
    offset = (start - t_green) % prog.cycle_s
    out = dict(programs)
    out[junction] = dataclasses.replace(prog, offset_s=float(offset))
    return out


#: Background pedestrians at signalised crosswalks (regular scenarios): the chance that one starts
#: across a crosswalk when its arm's traffic turns red (the parallel traffic's green; a second one
#: with half that chance), the walking speeds [m/s], and the reach from the ego's start [m] within
#: which crosswalks get walkers.
CROSSING_CHANCE = 0.8
CROSSING_SPEED = (1.0, 1.5)
CROSSING_RADIUS = 160.0


_CROSSWALK_GROUPS: dict[str, dict[int, int]] = {}


def crosswalk_crossing(cw) -> tuple[Array, Array, float]:
    """A crosswalk polygon's centre ``[2]``, unit long axis ``[2]`` and the half length [m] of a
    walk along it from kerb to kerb (1 m beyond each end)."""
    c = np.array(cw.centroid.coords[0])
    rect = np.array(cw.minimum_rotated_rectangle.exterior.coords)[:4]
    e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
    axis = e1 if np.linalg.norm(e1) > np.linalg.norm(e2) else e2
    return c, axis / np.linalg.norm(axis), max(np.linalg.norm(e1), np.linalg.norm(e2)) / 2 + 1.0


def crosswalk_groups(road_map: RoadMap) -> dict[int, int]:
    """Crosswalk index -> the light group of the approach it lies across (signalised junctions)."""
    if road_map.name not in _CROSSWALK_GROUPS:
        conns = [ln for ln in road_map.lanes.values() if ln.is_connector and ln.light_group is not None]
        starts = shapely.points(np.array([ln.centerline[0] for ln in conns]).reshape(-1, 2))
        out = {}
        for k, cw in enumerate(road_map.crosswalks):
            near = np.flatnonzero(shapely.distance(cw, starts) < 1.5) if conns else []
            if len(near):
                out[k] = int(conns[int(near[0])].light_group)
        _CROSSWALK_GROUPS[road_map.name] = out
    return _CROSSWALK_GROUPS[road_map.name]


def junction_pedestrians(plan: Plan, rng: np.random.Generator, radius: float = CROSSING_RADIUS,
                         chance: float = CROSSING_CHANCE) -> list[PedestrianSpec]:
    """Pedestrians crossing signalised crosswalks near the ego while their arm's traffic is red.

    With the two-phase plans that is the green of the traffic running alongside the crosswalk:
    only vehicles turning into the arm cross their path, and those give way. A crossing that began
    before the log starts is placed part-way across."""
    m = plan.map
    programs = plan.light_programs if plan.light_programs is not None else m.light_programs
    ego = plan.vehicles[0]
    ex, ey, _ = lane_point(m, ego.lane, ego.s)
    t0 = -HISTORY_STEPS * DT  # log start on the programs' clock
    t_end = plan.duration_s
    t = np.arange(t0 - 15.0, t_end, 0.1)
    out = []
    for k, group in sorted(crosswalk_groups(m).items()):
        c, axis, half = crosswalk_crossing(m.crosswalks[k])
        if np.hypot(c[0] - ex, c[1] - ey) > radius:
            continue
        prog = next((p for p in programs.values() if any(group in ph for ph in p.phases)), None)
        if prog is None:
            continue
        red = prog.states(t)[group] == LightState.RED
        onsets = t[1:][red[1:] & ~red[:-1]]
        # each red onset: a first walker with probability ``chance``, a second with chance / 2
        walkers = [float(onset) for onset in onsets for p in (chance, chance / 2) if rng.random() < p]
        for onset in walkers:
            sgn = 1.0 if rng.random() < 0.5 else -1.0
            speed = float(rng.uniform(*CROSSING_SPEED))
            t_start = float(onset + prog.all_red_s + rng.uniform(0.0, 4.0))
            if t_start >= t_end - 1.0:
                continue
            start, end = c - sgn * axis * half, c + sgn * axis * half
            if t_start < t0:  # already walking when the log starts
                walked = (t0 - t_start) * speed
                if walked >= 2 * half - 1.0:
                    continue
                start = start + sgn * axis * walked
                t_start = t0
            out.append(PedestrianSpec(start=start, end=end, speed=speed, start_time=t_start - t0))
    return out


KERB_OBSTACLE_CHANCE = 0.5  # regular scenarios without a scripted lead: chance of a kerbside obstacle
KERB_OBSTACLE_AHEAD = (30.0, 90.0)  # [m] along the ego's route from its start
KERB_OBSTACLE_EDGE = (0.75, 1.1)  # [m] its inner edge from the lane centreline
KERB_OBSTACLE_TRIES = 3  # points drawn along the route until one fits


def ego_path(plan: Plan):
    """(the path along the lanes the ego's route gives it, the ego's arc length on it at the start)."""
    ego = plan.vehicles[0]
    lanes, kind = follow_route(plan.map, ego.lane, ego.route, 0.0)
    path = build_path(plan.map, lanes, kind)
    return path, path.lane_start[ego.lane] + ego.s


def straight(lane, s0: float, s1: float, tol: float = 0.08) -> bool:
    """Whether ``lane``'s heading turns by at most ``tol`` rad between arc lengths ``s0`` and ``s1``."""
    hh = np.unwrap(lane.headings[(lane.s >= s0) & (lane.s <= s1)])
    return not len(hh) or hh.max() - hh.min() <= tol


def kerbside_obstacle(plan: Plan, rng: np.random.Generator, chance: float = KERB_OBSTACLE_CHANCE) -> list[Array]:
    """Maybe park a car or van sticking into the ego's kerb lane ahead (a double-parked or badly
    parked vehicle, as real logs have many of).

    With probability ``chance``, up to three points 30-90 m ahead along the lanes the ego's route
    gives it are drawn; at the first that lies on a kerb lane (no nearside neighbour), at least
    15 m from both lane ends, on a straight stretch and off crosswalks, a stopped vehicle is placed
    against the kerb with its inner edge 0.75-1.1 m from the lane centreline. Human drivers (the expert,
    background traffic) pass it with a small nudge inside the lane; a planner that keeps to the
    centreline with its full width (nuPlan's IDM planner: edge < 1.15 m) stops behind it. Nothing
    is placed when no point fits.

    Returns:
        box corners ``[4, 2]`` every 5 m along the ego's path from its start to the object, for
        the traffic spawner to keep clear (no background car starts between the ego and the
        object); empty when nothing was placed.
    """
    if rng.random() >= chance:
        return []
    m = plan.map
    edge = float(rng.uniform(*KERB_OBSTACLE_EDGE))
    van = rng.random() < 0.25
    if van:
        length, width, height = float(rng.uniform(5.5, 7.0)), float(rng.uniform(2.1, 2.3)), float(rng.uniform(2.2, 2.8))
    else:
        length, width, height = vehicle_size(rng)
    yaw = float(rng.uniform(-0.04, 0.04))
    path, start = ego_path(plan)
    nearside = 1.0 if m.left_hand else -1.0
    for ahead in rng.uniform(*KERB_OBSTACLE_AHEAD, size=KERB_OBSTACLE_TRIES):
        target = start + float(ahead)
        if target + length / 2 > path.length:
            continue
        lane_id = path.lanes[int(path.lane_pos[np.searchsorted(path.s, target)])]
        ln = m.lanes[lane_id]
        s_in = target - path.lane_start[lane_id]
        if ln.is_connector or (ln.left if m.left_hand else ln.right) is not None:
            continue
        if s_in - length / 2 < 15.0 or s_in + length / 2 > ln.length - 15.0:
            continue
        if not straight(ln, s_in - length, s_in + length):
            continue
        # the nearest corner (the box is turned by ``yaw``) lies ``edge`` from the centreline
        lat = edge + width / 2 * np.cos(yaw) + length / 2 * abs(np.sin(yaw))
        x, y, h = lane_point(m, lane_id, s_in, nearside * lat)
        body = shapely.Polygon(box_corners(x, y, h + yaw, length, width))
        # (the buffer lies inside the true 4 m distance, so the distance test only skips
        # crosswalks the buffered test would reject, without building their buffers)
        if any(cw.distance(body) <= 4.0 and cw.buffer(4.0).intersects(body) for cw in m.crosswalks):
            continue
        grown = body.buffer(0.5)
        if any(grown.intersects(shapely.Polygon(box_corners(o.x, o.y, o.yaw, o.length, o.width)))
               for o in plan.statics):
            continue
        plan.statics.append(StaticSpec(x, y, h + yaw, length, width, height, AgentType.VEHICLE, nudge=True))
        plan.meta["kerb_obstacle"] = {"ahead_m": round(float(ahead), 1), "edge_m": round(edge, 2), "van": bool(van)}
        s = np.arange(start, target, 5.0)
        xy, hs = path.point(s), path.heading_at(s)
        return [box_corners(float(p[0]), float(p[1]), float(a), 7.0, 2.5) for p, a in zip(xy, hs)]
    return []


def side_offset(road_map: RoadMap, lane: int, corners_list, toward_left: bool, clearance: float = 0.7) -> float:
    """The signed lateral offset [m] from ``lane``'s centreline (positive = left) that keeps the ego
    box ``clearance`` metres off every box in ``corners_list`` (``[4, 2]`` each) when passing on the
    left (``toward_left``) or the right."""
    ln = road_map.lanes[lane]
    lat_all = np.concatenate([project_points(ln.centerline, ln.s, c)[1] for c in corners_list])
    half = PACIFICA["width"] / 2
    if toward_left:
        return float(max(lat_all.max() + half + clearance, 0.0))
    return float(min(lat_all.min() - half - clearance, 0.0))


def route_from(road_map: RoadMap, lane: int, length: float, rng: np.random.Generator,
               via: int | None = None) -> list[int]:
    """A roadblock route from ``lane`` (through connector ``via`` first, when given)."""
    if via is None:
        route = random_route(road_map, lane, length, rng)
    else:
        conn = road_map.lanes[via]
        nxt_lane = conn.successors[0]
        rest = random_route(road_map, nxt_lane, max(length - road_map.lanes[lane].length - conn.length, 10.0), rng)
        route = [road_map.lanes[lane].roadblock, conn.roadblock, *rest]
    return route


def ego_spec(road_map: RoadMap, lane: int, s: float, speed: float, route: list[int],
             rng: np.random.Generator, **kw) -> VehicleSpec:
    return VehicleSpec(route=route, lane=lane, s=float(s), speed=float(speed), params=sample_driver(rng, ego=True),
                       length=PACIFICA["length"], width=PACIFICA["width"], height=PACIFICA["height"],
                       is_ego=True, **kw)


def vehicle_size(rng: np.random.Generator, long: bool = False) -> tuple[float, float, float]:
    if long:
        return float(rng.uniform(10.0, 12.5)), float(rng.uniform(2.45, 2.6)), float(rng.uniform(3.0, 3.6))
    return float(rng.uniform(4.3, 5.3)), float(rng.uniform(1.8, 2.1)), float(rng.uniform(1.4, 1.9))


def lane_point(road_map: RoadMap, lane: int, s: float, lateral: float = 0.0) -> tuple[float, float, float]:
    ln = road_map.lanes[lane]
    s = float(np.clip(s, 0.0, ln.length))
    x = float(np.interp(s, ln.s, ln.centerline[:, 0]))
    y = float(np.interp(s, ln.s, ln.centerline[:, 1]))
    h = float(np.interp(s, ln.s, np.unwrap(ln.headings)))
    return x - np.sin(h) * lateral, y + np.cos(h) * lateral, h


def lane_ahead(road_map: RoadMap, lane: int, s: float, dist: float) -> tuple[int, float] | None:
    """(lane, s) reached ``dist`` metres ahead along straight-preferring successors (None at a dead end)."""
    cur, pos = lane, s + dist
    while pos > road_map.lanes[cur].length:
        pos -= road_map.lanes[cur].length
        succ = road_map.lanes[cur].successors
        if not succ:
            return None
        straight = [x for x in succ if road_map.lanes[x].turn in (TurnKind.STRAIGHT, TurnKind.NONE)]
        cur = (straight or list(succ))[0]
    return cur, pos


# ---------------------------------------------------------------------------- traffic
def traffic_lanes(road_map: RoadMap, centre: Array, radius: float, allow_connectors: bool = False,
                  exclude: tuple[int, ...] = ()) -> list[int]:
    """The lanes :func:`spawn_traffic` fills by default: those within ``radius`` of ``centre``
    (connectors only if allowed), less ``exclude``."""
    return [lid for lid in road_map.lanes_near(centre, radius)
            if (allow_connectors or not road_map.lanes[lid].is_connector) and lid not in exclude]


def spawn_traffic(road_map: RoadMap, rng: np.random.Generator, centre: Array, radius: float,
                  gap_range: tuple[float, float], occupied: list[Array], speed_factor: float = 0.8,
                  lanes: list[int] | None = None, behavior: Behavior = Behavior.DEFAULT,
                  lane_changes: bool = True, route_length: float = 400.0, max_vehicles: int = 40,
                  base_speed: float | None = None, allow_connectors: bool = False) -> list[VehicleSpec]:
    """Place vehicles along lanes near ``centre`` with rear-axle gaps drawn from ``gap_range``.

    ``occupied`` holds box corners ``[4, 2]`` that new vehicles must keep 2 m away from (the ego,
    obstacles). Speeds start at ``speed_factor`` x the limit (or ``base_speed``), reduced so that
    each car can stop behind the car ahead and before the end of its lane.
    """
    if lanes is None:
        lanes = traffic_lanes(road_map, centre, radius, allow_connectors)
    specs: list[VehicleSpec] = []
    boxes = [b for b in occupied]
    for lid in lanes:
        lane = road_map.lanes[lid]
        if lane.is_connector and not allow_connectors:
            continue
        pos = lane.length - float(rng.uniform(2.0, gap_range[1]))
        prev_v, prev_pos = None, None
        while pos > 2.0 and len(specs) < max_vehicles:
            length, width, height = vehicle_size(rng)
            x, y, h = lane_point(road_map, lid, pos)
            if np.hypot(x - centre[0], y - centre[1]) <= radius:
                c = CENTER_FRAC * length
                corners = box_corners(x + np.cos(h) * c, y + np.sin(h) * c, h, length + 4.0, width + 1.5)
                clash = bool(boxes_overlap(corners[None], np.asarray(boxes)).any()) if boxes else False
                if not clash:
                    limit = lane_limit(lane)
                    v = base_speed if base_speed is not None else speed_factor * limit * float(rng.uniform(0.85, 1.1))
                    v = min(v, np.sqrt(2.0 * 2.5 * max(lane.length - pos - 3.0, 0.0)) + 1.0)
                    if prev_pos is not None:
                        room = prev_pos - pos - length - 2.0
                        v = min(v, max(room, 0.0) / 1.5, prev_v + 1.0)
                    v = max(float(v), 0.0)
                    try:
                        route = random_route(road_map, lid, route_length, rng)
                        follow_route(road_map, lid, route, 0.0)
                    except ValueError:
                        route = None
                    if route is not None:
                        params = sample_driver(rng)
                        if not lane_changes:
                            params = dataclasses.replace(params, speed_lane_changes=False)
                        specs.append(VehicleSpec(route=route, lane=lid, s=float(pos), speed=v, params=params,
                                                 length=length, width=width, height=height, behavior=behavior,
                                                 lane_changes=lane_changes))
                        boxes.append(box_corners(x + np.cos(h) * c, y + np.sin(h) * c, h, length, width))
                        prev_v, prev_pos = v, pos
            pos -= float(rng.uniform(*gap_range))
    return specs


def ego_box(x: float, y: float, yaw: float, grow: float = 0.0) -> Array:
    """Corners of the ego box for a rear-axle pose, optionally grown by ``grow`` on every side."""
    return box_corners(x + np.cos(yaw) * EGO_REAR_TO_CENTER, y + np.sin(yaw) * EGO_REAR_TO_CENTER, yaw,
                       PACIFICA["length"] + 2 * grow, PACIFICA["width"] + 2 * grow)


# ---------------------------------------------------------------------------- assembly
def realise(plan: Plan, scenario_id: str, scenario_type: str, seed: int, rng: np.random.Generator) -> Scenario:
    """Simulate the plan with the expert driver and assemble the :class:`Scenario` (unchecked)."""
    num_steps = HISTORY_STEPS + int(round(plan.duration_s / DT)) + 1
    road_map = plan.map
    if plan.light_programs is not None:
        road_map = dataclasses.replace(road_map, light_programs=plan.light_programs)
    times = (np.arange(num_steps) - HISTORY_STEPS) * DT
    lights = road_map.light_states(times)
    log = simulate(road_map, plan.vehicles, plan.statics, plan.pedestrians, num_steps, lights, rng, plan.bypass)

    # crop the map around everything that happens (plus a margin for the planners' look-ahead)
    pts = [log.ego[:, :2]]
    if len(log.vehicles):
        pts.append(log.vehicles[log.vehicle_valid][:, :2])
    ref_xy, ref_poses = None, None
    ego_route = list(plan.vehicles[0].route)
    if plan.long_tail:
        ref_lanes, _ = follow_route(road_map, plan.reference_lanes[0], ego_route_for(road_map, plan), 0.0)
        path = build_path(road_map, ref_lanes, "goal")
        start = plan.reference_start if plan.reference_start is not None else log.ego[HISTORY_STEPS, :2]
        s0, _ = project_points(path.xy, path.s, np.asarray(start)[None])
        limit = np.interp(path.s, path.s, np.where(np.isfinite(path.speed_limit), path.speed_limit, 15.0))
        # expert reference: the route centerline driven at the speed limit from the start point
        t = np.arange(num_steps - HISTORY_STEPS) * DT
        s_ref = s0[0] + np.concatenate([[0.0], np.cumsum(np.interp(s0[0] + 0 * t[1:], path.s, limit) * DT)])
        s_ref = np.minimum(s_ref, path.length)
        xy = path.point(s_ref)
        ref_poses = np.column_stack([xy, path.heading_at(s_ref)])
        ref_xy = path.xy
        pts.append(ref_xy)
    allpts = np.concatenate(pts)
    margin = 60.0
    box = (allpts[:, 0].min() - margin, allpts[:, 1].min() - margin,
           allpts[:, 0].max() + margin, allpts[:, 1].max() + margin)
    cropped = road_map.crop(*box, name=f"{road_map.name}@{scenario_id}")

    # agents: vehicles, then static objects, then pedestrians
    n_veh, n_st, n_ped = len(log.vehicles), len(plan.statics), len(plan.pedestrians)
    n = n_veh + n_st + n_ped
    states = np.zeros((n, num_steps, 5))
    valid = np.zeros((n, num_steps), bool)
    types = np.zeros(n, np.int64)
    size = np.zeros((n, 3))
    behavior = np.zeros(n, np.int64)
    trig = np.full(n, np.nan)
    ped_path = np.full((n, 4), np.nan)
    cross = np.full(n, np.nan)
    lanes: list[tuple[int, ...]] = []
    for k in range(n_veh):
        spec = plan.vehicles[k + 1]
        states[k], valid[k] = log.vehicles[k], log.vehicle_valid[k]
        types[k] = spec.agent_type
        size[k] = (spec.length, spec.width, spec.height)
        behavior[k] = spec.behavior
        lanes.append(tuple(lid for lid in log.vehicle_lanes[k] if lid in cropped.lanes))
    for m, st in enumerate(plan.statics):
        k = n_veh + m
        states[k, :] = (st.x, st.y, st.yaw, 0.0, 0.0)
        valid[k] = True
        types[k] = st.agent_type
        size[k] = (st.length, st.width, st.height)
        behavior[k] = st.behavior
        lanes.append(())
    for m, ped in enumerate(plan.pedestrians):
        k = n_veh + n_st + m
        states[k], valid[k] = log.pedestrians[m], log.pedestrian_valid[m]
        types[k] = AgentType.PEDESTRIAN
        size[k] = (ped.length, ped.width, ped.height)
        trig[k] = ped.trigger_distance if ped.trigger_distance is not None else np.nan
        ped_path[k] = (*ped.start, *ped.end)
        cross[k] = float(np.linalg.norm(ped.end - ped.start) / ped.speed)
        lanes.append(())
    # drop vehicles that never come near (keeps logs small)
    keep = np.ones(n, bool)
    for k in range(n_veh):
        if not valid[k].any():
            keep[k] = False
    agents = AgentTracks(ids=np.arange(1, n + 1)[keep], types=types[keep], size=size[keep], states=states[keep],
                         valid=valid[keep], behavior=behavior[keep],
                         lanes=tuple(ln for ln, kk in zip(lanes, keep) if kk),
                         trigger_distance=trig[keep], ped_path=ped_path[keep], cross_time=cross[keep])

    route = tuple(rb for rb in ego_route if rb in cropped.roadblocks)
    final_lane = int(log.ego_lane_per_step[-1])
    if plan.long_tail:
        goal = ref_poses[-1].copy()
        goal_lanes = tuple(lid for lid in plan.goal_lanes if lid in cropped.lanes)
        expert_reference = ref_poses
    else:
        goal = log.ego[-1, :3].copy()
        goal_lanes = tuple(lid for lid in cropped.roadblocks[cropped.lanes[final_lane].roadblock].lanes)
        expert_reference = log.ego[HISTORY_STEPS:, :3].copy()
    obstacles = plan.obstacle_points if plan.obstacle_points is not None else np.zeros((0, 2))
    meta = dict(plan.meta)
    meta["ego_lanes"] = [int(x) for x in log.ego_lanes]
    light_groups = np.array(cropped.light_groups, dtype=np.int64)
    cropped_lights = cropped.light_states(times) if len(light_groups) else np.zeros((num_steps, 0), np.uint8)
    return Scenario(
        id=scenario_id, type=scenario_type, town=plan.town, seed=seed, duration_s=plan.duration_s, map=cropped,
        ego=log.ego, agents=agents, light_groups=light_groups, light_states=cropped_lights, route=route,
        goal=goal, goal_lanes=goal_lanes, expert_reference=expert_reference, obstacle_points=obstacles,
        agent_behavior=plan.agent_behavior, early_stop=plan.long_tail, meta=meta,
    ), log


def ego_route_for(road_map: RoadMap, plan: Plan) -> list[int]:
    """The roadblock route the reference path follows (the ego's route, from the reference lane on)."""
    route = list(plan.vehicles[0].route)
    rb = road_map.lanes[plan.reference_lanes[0]].roadblock
    return route[route.index(rb):] if rb in route else route


# ---------------------------------------------------------------------------- checks
def expert_problems(sc: Scenario, log: WorldLog | None = None) -> list[str]:
    """What is wrong with the expert log: collisions (the ego with anything, a vehicle with a
    pedestrian or, in regular scenarios, with a parked object), leaving the drivable area, red
    lights, the tagged situation, the goal."""
    problems = []
    ego = sc.ego
    T = sc.num_steps
    # Shape: (T, 4, 2) ego corners.
    e_box = ego_box(ego[:, StateIdx.X], ego[:, StateIdx.Y], ego[:, StateIdx.YAW])
    ag = sc.agents
    if ag.num_agents:
        a_box = box_corners(ag.states[..., 0], ag.states[..., 1], ag.states[..., 2],
                            ag.size[:, None, 0], ag.size[:, None, 1])
        hit = boxes_overlap(e_box[None], a_box) & ag.valid
        if hit.any():
            k, step = np.argwhere(hit)[0]
            problems.append(f"collides with agent {int(ag.ids[k])} ({AgentType(int(ag.types[k])).name.lower()}) "
                            f"at t={(step - HISTORY_STEPS) * sc.dt:.1f}s")
        # no vehicle of the log runs into a pedestrian
        ped = ag.types == AgentType.PEDESTRIAN
        veh = np.isin(ag.types, [AgentType.VEHICLE, AgentType.BICYCLE])  # everything the driver steps
        if ped.any() and veh.any():
            hit = boxes_overlap(a_box[ped][:, None], a_box[veh][None]) & ag.valid[ped][:, None] & ag.valid[veh][None]
            if hit.any():
                p, v, step = np.argwhere(hit)[0]
                problems.append(f"vehicle {int(ag.ids[veh][v])} hits pedestrian {int(ag.ids[ped][p])} "
                                f"at t={(step - HISTORY_STEPS) * sc.dt:.1f}s")
        # regular scenarios: no vehicle of the log runs into a parked one (kerbside obstacles are
        # passed with a nudge)
        moving = veh & (ag.behavior != Behavior.STOPPED)
        parked = ag.behavior == Behavior.STOPPED
        if not sc.early_stop and moving.any() and parked.any():
            hit = (boxes_overlap(a_box[parked][:, None], a_box[moving][None])
                   & ag.valid[parked][:, None] & ag.valid[moving][None])
            if hit.any():
                p, v, step = np.argwhere(hit)[0]
                problems.append(f"vehicle {int(ag.ids[moving][v])} hits parked object {int(ag.ids[parked][p])} "
                                f"at t={(step - HISTORY_STEPS) * sc.dt:.1f}s")
    corners = e_box.reshape(-1, 2)
    dist = sc.map.distance_to_drivable(corners)
    if (dist > 0.3).any():
        step = int(np.argmax(dist > 0.3)) // 4
        problems.append(f"leaves the drivable area by {dist.max():.2f} m at t={(step - HISTORY_STEPS) * sc.dt:.1f}s")
    # red lights: the ego must not enter a connector while its light is red
    if log is not None:
        col = {int(g): k for k, g in enumerate(sc.light_groups)}
        lanes = log.ego_lane_per_step
        for step in range(1, T):
            cur, prev = int(lanes[step]), int(lanes[step - 1])
            if cur != prev and cur in sc.map.lanes:
                lane = sc.map.lanes[cur]
                if lane.is_connector and lane.light_group is not None and lane.light_group in col:
                    if sc.light_states[step - 1, col[lane.light_group]] == LightState.RED:
                        problems.append(f"runs a red light at t={(step - HISTORY_STEPS) * sc.dt:.1f}s")
                        break
    if sc.type.startswith("starting_") and log is not None:
        # the tagged situation: the ego starts through the junction (a permissive turn may wait
        # for oncoming traffic, but not for the whole scenario)
        used = {int(lid) for lid in np.unique(log.ego_lane_per_step)}
        if not any(sc.map.lanes[lid].is_connector for lid in used if lid in sc.map.lanes):
            problems.append("does not enter the junction")
    if sc.type == "changing_lane" and log is not None:
        # the tagged situation: the ego changes lanes inside a roadblock (it may not find a gap
        # and stop at the end of its lane)
        rbs = [sc.map.lanes[lid].roadblock for lid in log.ego_lanes if lid in sc.map.lanes]
        if len(rbs) == len(set(rbs)):
            problems.append("does not change lanes")
    if sc.type == "waiting_for_pedestrian_to_cross":
        # the tagged situation: the ego slows well below its start speed for the crossing pedestrian
        v = ego[HISTORY_STEPS:, StateIdx.VX]
        if v.min() >= 0.4 * v[0]:
            problems.append("does not yield to the pedestrian")
    if sc.early_stop:
        ref = sc.expert_reference
        if len(sc.obstacle_points):
            path_s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(ref[:, :2], axis=0), axis=1))])
            if path_s[-1] > 1.0:
                keep = np.concatenate([[True], np.diff(path_s) > 1e-6])
                xy, s = ref[keep, :2], path_s[keep]
                s_obs, _ = project_points(xy, s, sc.obstacle_points)
                s_ego, _ = project_points(xy, s, ego[-1:, :2])
                if s_ego[0] < s_obs.max() + 1.0:
                    problems.append("does not get past the obstacles")
        if sc.type.endswith("traffic_density"):
            final_lane = sc.map.lane_at(ego[-1, :2], float(ego[-1, StateIdx.YAW]))
            if final_lane not in sc.goal_lanes:
                problems.append("does not reach the goal lane")
    return problems
