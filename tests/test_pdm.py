"""Tests of PDM-Closed: proposals, rollout, every scorer term, the SAH scorer, the emergency brake,
the config, and a planner smoke test on one generated scenario. Hand-built maps and states."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from sah_cli.map.model import Lane, RoadMap, Roadblock
from sah_cli.planners.pdm import (PDMClosedPlanner, PDMScorer, PDMScorerConfig, SAHScorer, SAHScorerConfig,
                                  ScoringContext, build_pdm_planner, planner_config_from_dict)
from sah_cli.planners.pdm.centerline import build_centerline, correct_route, dijkstra_lanes, route_lanes
from sah_cli.planners.pdm.collision import obb_distance, obb_overlap
from sah_cli.planners.pdm.comfort import is_comfortable, savgol_matrix
from sah_cli.planners.pdm.config import BrakeConfig, IDMPolicyConfig
from sah_cli.planners.pdm.drivable import local_drivable_area
from sah_cli.planners.pdm.emergency import brake_trajectory, correcting_velocity, needs_emergency_brake
from sah_cli.planners.pdm.forecast import build_forecast
from sah_cli.planners.pdm.path import Path
from sah_cli.planners.pdm.proposals import (lead_candidates, proposal_grid, proposal_paths, target_speeds,
                                            unroll_idm)
from sah_cli.planners.pdm.scorer import normalise_progress
from sah_cli.sim.lqr import simulate_proposals
from sah_cli.sim.types import PACIFICA, AgentFrame, PlannerInitialization, PlannerInput
from sah_cli.types import EGO_STATE_DIM, AgentType, SahError, StateIdx

S = StateIdx
DT = 0.1
T = 41  # scored states (4 s)
W = 3.5  # lane width [m]
D = PACIFICA.rear_axle_to_center  # rear axle -> centre (1.461 m)
FRONT = PACIFICA.front_length  # rear axle -> front bumper (4.049 m)


# ------------------------------------------------------------------------------------------ fixtures
def straight_lane(lid: int, x0: float, x1: float, y: float, rb: int, limit: float = 15.0, **kw) -> Lane:
    """A straight lane from x0 to x1 (either direction) at height y, a vertex every 1 m."""
    n = int(abs(x1 - x0)) + 1
    x = np.linspace(x0, x1, n)
    sign = 1.0 if x1 > x0 else -1.0
    c = np.column_stack([x, np.full(n, y)])
    return Lane(id=lid, centerline=c, left_boundary=c + [0.0, sign * W / 2], right_boundary=c - [0.0, sign * W / 2],
                width=W, speed_limit=limit, roadblock=rb, **kw)


def road() -> RoadMap:
    """Two lanes towards +x (y = 0 and 3.5, x -50..300, roadblock 100) and an oncoming lane at y = 7
    (roadblock 200). The road spans y in [-1.75, 8.75]."""
    lanes = [straight_lane(1, -50, 300, 0.0, 100, left=2), straight_lane(2, -50, 300, W, 100, right=1),
             straight_lane(3, 300, -50, 2 * W, 200)]
    rbs = {100: Roadblock(100, (2, 1)), 200: Roadblock(200, (3,))}
    return RoadMap(name="test/pdm", lanes={ln.id: ln for ln in lanes}, roadblocks=rbs)


ROAD = road()
ROUTE = (100,)


def states_line(x0: float, y: float, v: float, n: int = 1, yaw: float = 0.0, accel: float = 0.0) -> np.ndarray:
    """``[n, T, S]`` rear-axle states moving along ``yaw`` from (x0, y) at speed v (+ accel)."""
    t = np.arange(T) * DT
    dist = v * t + 0.5 * accel * t * t
    out = np.zeros((n, T, EGO_STATE_DIM))
    out[..., S.X] = x0 + dist * math.cos(yaw)
    out[..., S.Y] = y + dist * math.sin(yaw)
    out[..., S.YAW] = yaw
    out[..., S.VX] = v + accel * t
    out[..., S.AX] = accel
    return out


def frame(objects: list[dict]) -> AgentFrame:
    """Objects as dicts: x, y, yaw, v (along yaw), type, length, width."""
    if not objects:
        return AgentFrame.empty()
    st = [[o["x"], o["y"], o.get("yaw", 0.0), o.get("v", 0.0) * math.cos(o.get("yaw", 0.0)),
           o.get("v", 0.0) * math.sin(o.get("yaw", 0.0))] for o in objects]
    size = [[o.get("length", 4.5), o.get("width", 2.0), 1.5] for o in objects]
    return AgentFrame(np.arange(1, len(objects) + 1), [int(o.get("type", AgentType.VEHICLE)) for o in objects],
                      size, st)


def context(objects: list[dict] = (), ego_x: float = 0.0, ego_y: float = 0.0, lead: int | None = None,
            speed_limit: float = 15.0) -> ScoringContext:
    ego = np.zeros(EGO_STATE_DIM)
    ego[S.X], ego[S.Y] = ego_x, ego_y
    lanes = route_lanes(ROAD, ROUTE)
    forecast = build_forecast(frame(list(objects)), ego, ROAD, {}, lanes, 80, DT)
    centerline = Path(ROAD.lanes[1].centerline)
    drivable = local_drivable_area(ROAD, ego[:2] + [D, 0.0], 50.0, lanes)
    return ScoringContext(ego, forecast, drivable, centerline, lanes, ROAD, speed_limit, lead, dt=DT)


def pdm_score(states: np.ndarray, objects: list[dict] = (), **kw):
    return PDMScorer().score(states, context(objects, **kw))


# ------------------------------------------------------------------------------------------ proposals
def test_proposal_grid_index_is_lateral_times_policies_plus_longitudinal():
    policies = target_speeds(15.0, IDMPolicyConfig())
    path_of, target = proposal_grid(3, policies)
    assert len(path_of) == 15
    np.testing.assert_allclose(policies, [3.0, 6.0, 9.0, 12.0, 15.0])
    for i in range(15):
        assert path_of[i] == i // 5 and target[i] == policies[i % 5]
    np.testing.assert_allclose(target_speeds(float("nan"), IDMPolicyConfig()), [3.0, 6.0, 9.0, 12.0, 15.0])
    np.testing.assert_allclose(target_speeds(10.0, IDMPolicyConfig()), [2.0, 4.0, 6.0, 8.0, 10.0])


def test_proposals_follow_the_centerline_and_its_offsets_at_their_target_speeds():
    paths = proposal_paths(Path(ROAD.lanes[1].centerline), (-1.0, 1.0))
    policies = target_speeds(10.0, IDMPolicyConfig())
    path_of, target = proposal_grid(3, policies)
    fc = build_forecast(AgentFrame.empty(), np.zeros(EGO_STATE_DIM), ROAD, {}, frozenset(), 80, DT)
    offsets = np.array([0.0, -1.0, 1.0])
    s0 = np.full(3, 50.0)
    cands = lead_candidates(paths, offsets, s0, 80.0, fc, 41, PACIFICA.half_width)
    roll = unroll_idm(paths, path_of, s0, 5.0, target, cands, 80, DT, 2, IDMPolicyConfig())
    assert roll.poses.shape == (15, 81, 3)
    for lateral, y in enumerate([0.0, -1.0, 1.0]):  # offset -1 m is to the right of travel
        np.testing.assert_allclose(roll.poses[lateral * 5:(lateral + 1) * 5, :, 1], y, atol=1e-9)
    np.testing.assert_allclose(roll.poses[..., 2], 0.0, atol=1e-9)
    # free road: each policy settles at its target speed, faster policies get further
    np.testing.assert_allclose(roll.speed[:, -1], target, atol=0.15)
    assert np.all(np.diff(roll.progress[:5, -1]) > 0)
    np.testing.assert_allclose(roll.progress[:, 0], 50.0)


def test_idm_stops_behind_a_stopped_lead_and_the_step_one_quirk_is_optional():
    paths = proposal_paths(Path(ROAD.lanes[1].centerline), (-1.0, 1.0))
    path_of, target = proposal_grid(3, target_speeds(10.0, IDMPolicyConfig()))
    offsets = np.array([0.0, -1.0, 1.0])
    s0 = np.full(3, 50.0)  # x = 0 (the paths start at x = -50)
    car = build_forecast(frame([{"x": 30.0, "y": 0.0}]), np.zeros(EGO_STATE_DIM), ROAD, {}, frozenset(), 80, DT)
    cands = lead_candidates(paths, offsets, s0, 80.0, car, 41, PACIFICA.half_width)
    roll = unroll_idm(paths, path_of, s0, 10.0, target, cands, 80, DT, 2, IDMPolicyConfig())
    # every proposal (the offset paths still overlap the car) stops behind its rear bumper (progress 77.75)
    front = roll.progress[:, -1] + FRONT
    assert np.all(front <= 77.75) and np.all(front >= 77.75 - 3.0)
    assert np.all(np.abs(roll.speed[:, -1]) < 0.5)
    # the first IDM step on a free road at the target speed: PDM's quirk brakes at -decel_max
    free = build_forecast(AgentFrame.empty(), np.zeros(EGO_STATE_DIM), ROAD, {}, frozenset(), 80, DT)
    cands = lead_candidates(paths, offsets, s0, 80.0, free, 41, PACIFICA.half_width)
    quirk = unroll_idm(paths, path_of, s0, 10.0, target, cands, 80, DT, 2, IDMPolicyConfig(zero_first_lead=True))
    fixed = unroll_idm(paths, path_of, s0, 10.0, target, cands, 80, DT, 2, IDMPolicyConfig())
    np.testing.assert_allclose(quirk.speed[:, 1], 10.0 - 0.3)
    assert fixed.speed[4, 1] == pytest.approx(10.0, abs=0.01)


def test_agents_ahead_and_red_light_for_the_sah_decision():
    """SAH-Drive reads from the rule step: the most agents in one proposal's corridor ahead of its
    progress over the lead-update steps, and whether a red light is ever the nearest object ahead."""
    paths = proposal_paths(Path(ROAD.lanes[1].centerline), (-1.0, 1.0))
    path_of, target = proposal_grid(3, target_speeds(10.0, IDMPolicyConfig()))
    offsets = np.array([0.0, -1.0, 1.0])
    s0 = np.full(3, 50.0)
    cars = [{"x": 20.0, "y": 0.0}, {"x": 35.0, "y": 0.0}, {"x": -20.0, "y": 0.0}, {"x": 25.0, "y": 8.0}]
    fc = build_forecast(frame(cars), np.zeros(EGO_STATE_DIM), ROAD, {}, frozenset(), 80, DT)
    cands = lead_candidates(paths, offsets, s0, 80.0, fc, 41, PACIFICA.half_width)
    roll = unroll_idm(paths, path_of, s0, 10.0, target, cands, 80, DT, 2, IDMPolicyConfig())
    assert roll.agents_ahead == 2  # the two cars ahead in the lane; not the one behind, nor the far-off one
    assert not roll.red_light_ahead
    empty = build_forecast(AgentFrame.empty(), np.zeros(EGO_STATE_DIM), ROAD, {}, frozenset(), 80, DT)
    roll = unroll_idm(paths, path_of, s0, 10.0, target, lead_candidates(paths, offsets, s0, 80.0, empty, 41,
                                                                       PACIFICA.half_width),
                      80, DT, 2, IDMPolicyConfig())
    assert roll.agents_ahead == 0 and not roll.red_light_ahead
    # a red connector 40 m ahead, no car before it: the nearest object ahead is the red light
    from sah_cli.types import LightState

    lanes = [straight_lane(10, 0, 50, 0.0, 1, successors=(11,)),
             straight_lane(11, 50, 70, 0.0, 2, predecessors=(10,), successors=(12,), is_connector=True, light_group=7),
             straight_lane(12, 70, 200, 0.0, 3, predecessors=(11,))]
    rmap = RoadMap("test/red", {ln.id: ln for ln in lanes},
                   {1: Roadblock(1, (10,)), 2: Roadblock(2, (11,)), 3: Roadblock(3, (12,))})
    centre, _, _ = build_centerline(rmap, (1, 2, 3), 10)
    paths = proposal_paths(centre, (-1.0, 1.0))
    ego = np.zeros(EGO_STATE_DIM)
    ego[S.X] = 10.0
    s0 = np.full(3, 10.0)
    for light, red in ((LightState.RED, True), (LightState.GREEN, False)):
        fc = build_forecast(AgentFrame.empty(), ego, rmap, {7: light}, frozenset({10, 11, 12}), 80, DT)
        cands = lead_candidates(paths, offsets, s0, 80.0, fc, 41, PACIFICA.half_width)
        roll = unroll_idm(paths, path_of, s0, 10.0, target, cands, 80, DT, 2, IDMPolicyConfig())
        assert roll.red_light_ahead is red and roll.agents_ahead == 0


# ------------------------------------------------------------------------------------------ rollout
def test_rollout_on_a_straight_line_matches_constant_speed_motion():
    path = Path(np.column_stack([np.linspace(0, 200, 201), np.zeros(201)]))
    v = 8.0
    poses = path.interpolate(v * np.arange(T) * DT + 1e-5)[None]
    start = np.zeros(EGO_STATE_DIM)
    start[S.VX] = v
    st = simulate_proposals(start, poses, DT)
    t = np.arange(T) * DT
    np.testing.assert_allclose(st[0, :, S.X], v * t, atol=1e-3)
    np.testing.assert_allclose(st[0, :, S.Y], 0.0, atol=1e-9)
    np.testing.assert_allclose(st[0, :, S.VX], v, atol=1e-3)


def test_rollout_on_a_circle_matches_the_circle():
    r, v = 30.0, 6.0
    ang = np.linspace(0.0, math.pi, 600)
    path = Path(np.column_stack([r * np.sin(ang), r * (1.0 - np.cos(ang))]))
    t = np.arange(T) * DT
    poses = path.interpolate(v * t)[None]
    start = np.zeros(EGO_STATE_DIM)
    start[S.VX] = v
    start[S.STEER] = math.atan(PACIFICA.wheel_base / r)
    start[S.YAW_RATE] = v / r
    st = simulate_proposals(start, poses, DT)
    phi = v * t / r  # the closed-form circle; the tracker stays within 0.1 m of it (forward Euler lags)
    np.testing.assert_allclose(st[0, :, S.X], r * np.sin(phi), atol=0.1)
    np.testing.assert_allclose(st[0, :, S.Y], r * (1.0 - np.cos(phi)), atol=0.1)
    np.testing.assert_allclose(np.hypot(st[0, :, S.X], st[0, :, S.Y] - r), r, atol=0.1)
    np.testing.assert_allclose(st[0, :, S.YAW], phi, atol=0.02)
    np.testing.assert_allclose(st[0, :, S.VX], v, atol=0.05)


# ------------------------------------------------------------------------------------------ geometry
def test_path_interpolation_projection_and_offsets():
    path = Path(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))  # joint vertex repeated
    assert len(path) == 3 and path.length == pytest.approx(20.0)
    np.testing.assert_allclose(path.interpolate(np.array([5.0, 15.0]))[:, :2], [[5.0, 0.0], [10.0, 5.0]])
    s, lat, _, _ = path.frenet(np.array([[4.0, 1.0], [11.0, 7.0]]))
    np.testing.assert_allclose(s, [4.0, 17.0])
    np.testing.assert_allclose(lat, [1.0, -1.0])
    left = path.offset(1.0)
    np.testing.assert_allclose(left.xy[0], [0.0, 1.0])


def test_box_overlap_and_distance():
    assert obb_overlap(4.0, 0.0, 1.0, 0.0, 2.0, 1.0, 1.0, 0.0, 2.0, 1.0)  # touching
    assert not obb_overlap(4.1, 0.0, 1.0, 0.0, 2.0, 1.0, 1.0, 0.0, 2.0, 1.0)
    assert float(obb_distance(0.0, 0.0, 1.0, 0.0, 2.0, 1.0, 7.0, 0.0, 1.0, 0.0, 2.0, 1.0)) == pytest.approx(3.0)
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    d = obb_distance(0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 5.0, 0.0, c, s, 1.0, 1.0)
    assert float(d) == pytest.approx(5.0 - 1.0 - math.sqrt(2.0))


def test_ego_areas_match_a_brute_force_point_in_polygon():
    rng = np.random.default_rng(3)
    n = 400
    st = states_line(0.0, 0.0, 0.0, n=n)
    st[..., S.X] = rng.uniform(-20.0, 120.0, (n, 1))
    st[..., S.Y] = rng.uniform(-3.0, 9.0, (n, 1)) + np.linspace(0.0, 1.0, T)
    st[..., S.YAW] = rng.normal(0.0, 0.3, (n, 1))
    from sah_cli.planners.pdm.scorer import Footprints

    fp = Footprints.of(st)
    ctx = context()
    areas = ctx.drivable.ego_areas(fp.corners(), fp.centres)
    polys = [ROAD.lanes[int(k)].polygon for k in ctx.drivable.keys]
    pts = np.concatenate([fp.corners(), fp.centres[..., None, :]], axis=2).reshape(-1, 5, 2)
    inside = np.stack([np.stack([shapely.contains_xy(poly, pts[:, c, 0], pts[:, c, 1]) for c in range(5)], axis=1)
                       for poly in polys], axis=1)  # Shape: (F, P, 5)
    corners = inside[:, :, :4]
    multiple = (corners.any(axis=2).sum(axis=1) > 1) & ~corners.all(axis=2).any(axis=1)
    non_drivable = ~corners.any(axis=1).all(axis=1)
    oncoming = ~(inside[:, :, 4] & ctx.drivable.on_route[None, :]).any(axis=1)
    np.testing.assert_array_equal(areas.multiple_lanes.reshape(-1), multiple)
    np.testing.assert_array_equal(areas.non_drivable.reshape(-1), non_drivable)
    np.testing.assert_array_equal(areas.oncoming.reshape(-1), oncoming)
    assert multiple.any() and non_drivable.any() and oncoming.any() and not non_drivable.all()
    # a second query hits the cached raster cells and gives the same answer
    again = ctx.drivable.ego_areas(fp.corners(), fp.centres)
    np.testing.assert_array_equal(again.multiple_lanes, areas.multiple_lanes)


# ------------------------------------------------------------------------------------------ scorer terms
def test_point_polygons_match_brute_force_where_lanes_overlap():
    """The raster cache of the chunk index, on lanes that overlap (cells inside one, two and three
    polygons, and cells crossed by boundaries), gives shapely's point-in-polygon pairs exactly, on
    the first query (cells classified) and on a second one (cells cached)."""
    from sah_cli.planners.pdm.drivable import ChunkIndex

    lanes = [straight_lane(1, 0, 60, 0.0, 1), straight_lane(2, 0, 60, 1.5, 1), straight_lane(3, 20, 40, 0.8, 2),
             straight_lane(4, 60, 0, 8.0, 3)]
    rmap = RoadMap(name="test/overlap", lanes={ln.id: ln for ln in lanes},
                   roadblocks={1: Roadblock(1, (1, 2)), 2: Roadblock(2, (3,)), 3: Roadblock(3, (4,))})
    index = ChunkIndex(rmap)
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(-5.0, 65.0, 4000), rng.uniform(-3.0, 11.0, 4000)])
    polys = [rmap.lanes[int(k)].polygon for k in index.keys]
    truth = {(int(q), p) for p, poly in enumerate(polys) for q in np.flatnonzero(shapely.contains_xy(poly, *pts.T))}
    for _ in range(2):
        qi, poly = index.point_polygons(pts)
        assert len(qi) == len(truth) and set(zip(qi.tolist(), poly.tolist())) == truth
    assert max(len(key) for key in index._sets) == 3  # some uniform cells lie inside all of lanes 1, 2, 3


def test_collision_with_a_stopped_car_ahead_is_at_fault_and_recorded():
    st = states_line(0.0, 0.0, 10.0)
    res = pdm_score(st, [{"x": 25.0, "y": 0.0}])
    assert res.terms["no_at_fault_collision"][0] == 0.0 and res.scores[0] == 0.0
    # ego front (x + 4.049) reaches the car's rear (22.75) when 10 t >= 18.701
    assert res.collision_step[0] == math.ceil(18.701 / 1.0)
    static = pdm_score(st, [{"x": 25.0, "y": 0.0, "type": AgentType.TRAFFIC_CONE, "length": 0.5, "width": 0.5}])
    assert static.terms["no_at_fault_collision"][0] == 0.5


def test_collisions_that_are_not_the_egos_fault():
    # the ego is stopped and a car drives into it from behind
    stopped = pdm_score(states_line(0.0, 0.0, 0.0), [{"x": -12.0, "y": 0.0, "v": 8.0}])
    assert stopped.terms["no_at_fault_collision"][0] == 1.0 and np.isinf(stopped.collision_step[0])
    # the ego drives slowly and a faster car hits it from behind (active rear)
    rear = pdm_score(states_line(0.0, 0.0, 2.0), [{"x": -12.0, "y": 0.0, "v": 9.0}])
    assert rear.terms["no_at_fault_collision"][0] == 1.0
    # a car alongside cuts into the ego's lane (lateral collision); the ego is inside one lane
    cut_in = [{"x": D, "y": 2.6, "v": 10.0, "yaw": -0.12}]
    lateral = pdm_score(states_line(0.0, 0.0, 10.0), cut_in)
    assert lateral.terms["no_at_fault_collision"][0] == 1.0 and np.isinf(lateral.collision_step[0])
    # ... but at fault when the ego straddles two lanes
    straddle = pdm_score(states_line(0.0, W / 2, 10.0), [{"x": D, "y": W / 2 + 2.6, "v": 10.0, "yaw": -0.12}])
    assert straddle.terms["no_at_fault_collision"][0] == 0.0 and straddle.collision_step[0] < 10


def test_drivable_area_compliance():
    ok = pdm_score(states_line(0.0, 0.0, 5.0))
    assert ok.terms["drivable_area"][0] == 1.0
    off = pdm_score(states_line(0.0, -1.5, 5.0))  # right corners beyond the road edge at y = -1.75
    assert off.terms["drivable_area"][0] == 0.0 and off.scores[0] == 0.0
    # SAH: the map box is reduced by 0.3 sqrt(2) m, and all off-road means all compliant
    sah = SAHScorer().score(np.concatenate([states_line(0.0, -0.5, 5.0), states_line(0.0, -1.5, 5.0)]), context())
    np.testing.assert_allclose(sah.terms["drivable_area"], [1.0, 0.0])
    all_off = SAHScorer().score(states_line(0.0, -1.5, 5.0), context())
    assert all_off.terms["drivable_area"][0] == 1.0


@pytest.mark.parametrize("speed, expected", [(0.4, 1.0), (1.0, 0.5), (5.0, 0.0)])
def test_driving_direction_from_the_longest_run_in_oncoming_traffic(speed, expected):
    # in the oncoming lane (y = 7) for the whole 4 s: 1.6 m, 4 m or 20 m against the traffic
    res = pdm_score(states_line(0.0, 2 * W, speed))
    assert res.terms["driving_direction"][0] == expected


def test_progress_normalisation_and_the_threshold():
    np.testing.assert_allclose(normalise_progress(np.array([10.0, 20.0, 5.0]), np.array([1.0, 1.0, 0.5]), 0.1),
                               [0.5, 1.0, 0.125])
    np.testing.assert_allclose(normalise_progress(np.array([0.05, 0.02, 0.0]), np.array([1.0, 0.0, 1.0]), 0.1),
                               [1.0, 0.0, 1.0])
    res = pdm_score(np.concatenate([states_line(0.0, 0.0, 5.0), states_line(0.0, 0.0, 10.0)]))
    np.testing.assert_allclose(res.terms["progress_raw"], [20.0, 40.0], atol=1e-6)
    np.testing.assert_allclose(res.terms["progress"], [0.5, 1.0])
    # a standing batch gets full progress
    still = pdm_score(np.concatenate([states_line(0.0, 0.0, 0.0), states_line(0.0, 0.0, 0.02)]))
    np.testing.assert_allclose(still.terms["progress"], [1.0, 1.0])


SLOWER_CAR = [{"x": FRONT + 9.0 + 2.25, "y": 0.0, "v": 8.0}]  # 9 m ahead of the bumper, 2 m/s slower


def test_ttc_projects_the_ego_ahead_and_skips_stopped_steps():
    # closing at 2 m/s on a 9 m gap: the 0.9 s projection (1.8 m closer) hits at 3.6 s, no collision in 4 s
    res = pdm_score(states_line(0.0, 0.0, 10.0), SLOWER_CAR)
    assert res.terms["ttc"][0] == 0.0 and res.terms["no_at_fault_collision"][0] == 1.0
    assert 32 <= res.ttc_step[0] <= 36  # forecast samples every 0.2 s (floor)
    far = pdm_score(states_line(0.0, 0.0, 10.0), [{"x": D + 60.0, "y": 0.0, "v": 10.0}])
    assert far.terms["ttc"][0] == 1.0
    # a car beside, not ahead, in the same single lane situation: no infraction
    beside = pdm_score(states_line(0.0, 0.0, 10.0), [{"x": D, "y": W, "v": 10.0}])
    assert beside.terms["ttc"][0] == 1.0
    # the stopped ego is skipped by PDM; SAH projects at 1.5 m/s and sees the car 0.6 m ahead
    close = [{"x": D + 2.588 + 2.25 + 0.6, "y": 0.0}]
    assert pdm_score(states_line(0.0, 0.0, 0.0), close).terms["ttc"][0] == 1.0
    assert SAHScorer().score(states_line(0.0, 0.0, 0.0), context(close)).terms["ttc"][0] == 0.0


def test_comfort_terms_and_the_savitzky_golay_filter():
    assert pdm_score(states_line(0.0, 0.0, 10.0)).terms["comfort"][0] == 1.0
    assert pdm_score(states_line(0.0, 0.0, 5.0, accel=2.5)).terms["comfort"][0] == 0.0  # > 2.40 m/s^2
    assert pdm_score(states_line(0.0, 0.0, 5.0, accel=2.2)).terms["comfort"][0] == 1.0
    turning = states_line(0.0, 0.0, 5.0)
    turning[..., S.YAW] = 1.0 * np.arange(T) * DT  # yaw rate 1 rad/s > 0.95
    assert is_comfortable(turning, DT, PDMScorerConfig().comfort)[0] == 0.0
    # the filter reproduces polynomials up to its order, and their derivatives
    x = np.arange(41) * DT
    sig = 3.0 * x * x - x + 2.0
    np.testing.assert_allclose(savgol_matrix(41, 41, 2) @ sig, sig, atol=1e-9)
    np.testing.assert_allclose(savgol_matrix(41, 5, 2, 1, DT) @ sig, 6.0 * x - 1.0, atol=1e-8)
    np.testing.assert_allclose(savgol_matrix(41, 5, 3, 2, DT) @ sig, 6.0, atol=1e-6)
    # an even window evaluates the interior fit half a sample late (scipy's convolution origin)
    lin = np.arange(20, dtype=np.float64)
    out = savgol_matrix(20, 8, 2) @ lin
    np.testing.assert_allclose(out[:4], lin[:4], atol=1e-9)
    np.testing.assert_allclose(out[4:16], lin[4:16] + 0.5, atol=1e-9)


def test_pdm_aggregation_is_multiplicative_times_weighted():
    res = pdm_score(states_line(0.0, 0.0, 10.0), SLOWER_CAR)
    assert res.scores[0] == pytest.approx((5.0 * 1.0 + 5.0 * 0.0 + 2.0 * 1.0) / 12.0)


# ------------------------------------------------------------------------------------------ SAH scorer
def test_sah_weights_and_batch_wide_progress():
    sah = SAHScorer()
    clean = sah.score(states_line(0.0, 0.0, 10.0), context())
    assert clean.scores[0] == pytest.approx(100.0)
    for name in ("progress", "ttc", "comfort", "lane_following", "proximity"):
        assert clean.terms[name][0] == pytest.approx(1.0)
    # failing TTC alone: 100 (16 - 5) / 16
    ttc = sah.score(states_line(0.0, 0.0, 10.0), context(SLOWER_CAR))
    assert ttc.terms["ttc"][0] == 0.0 and ttc.scores[0] == pytest.approx(68.75)
    # failing comfort alone: 93.75
    jerky = sah.score(states_line(0.0, 0.0, 5.0, accel=2.2), context())  # > SAH's 2.0 m/s^2
    lane = jerky.terms["lane_following"][0]
    assert jerky.terms["comfort"][0] == 0.0
    assert jerky.scores[0] == pytest.approx(100.0 * (4.0 + 5.0 + 0.0 + lane + 5.0) / 16.0)
    # a collision does not zero the score, it only gates progress
    crash = sah.score(states_line(0.0, 0.0, 10.0), context([{"x": 25.0, "y": 0.0}]))
    assert crash.terms["no_at_fault_collision"][0] == 0.0 and crash.terms["progress"][0] == 0.0
    assert crash.scores[0] > 0.0
    # progress is normalised over the whole batch: adding a faster proposal halves the slow one's
    slow = states_line(0.0, 0.0, 5.0)
    alone = sah.score(slow, context())
    joint = sah.score(np.concatenate([slow, states_line(0.0, 0.0, 10.0)]), context())
    assert alone.terms["progress"][0] == 1.0
    assert joint.terms["progress"][0] == pytest.approx(0.5)
    assert joint.scores[0] == pytest.approx(alone.scores[0] - 100.0 * 4.0 * 0.5 / 16.0, abs=1e-6)


def test_sah_lane_following_speed_limit_and_proximity():
    sah = SAHScorer()
    # 1 m off the lane centre; SAH measures to every 5th centerline vertex (here every 5 m, from x = -50)
    offset = sah.score(states_line(0.0, 1.0, 5.0), context())
    x = 5.0 * np.arange(0, T, 5) * DT
    d = np.hypot(np.abs((x + 2.5) % 5.0 - 2.5), 1.0)
    assert offset.terms["lane_following"][0] == pytest.approx(np.mean(((10.0 - d) / 10.0 + 1.0) / 2.0))
    fast = sah.score(states_line(0.0, 0.0, 16.0), context(speed_limit=15.0))
    assert fast.terms["speed_limit"][0] == pytest.approx(1.0 - 41 * 1.0 * DT / (2.23 * 4.0))
    lead = [{"x": D + 2.588 + 2.25 + 0.5, "y": 0.0, "v": 0.0}]
    near = sah.score(states_line(0.0, 0.0, 0.0), context(lead, lead=0))
    assert near.terms["proximity"][0] == pytest.approx(0.5)


def test_scorers_take_any_batch_size():
    rng = np.random.default_rng(0)
    for n in (1, 15, 40):
        st = np.concatenate([states_line(0.0, float(y), float(v)) for y, v in zip(rng.uniform(-1, 4, n),
                                                                                    rng.uniform(0, 12, n))])
        for scorer in (PDMScorer(), SAHScorer()):
            res = scorer.score(st, context([{"x": 40.0, "y": 0.0, "v": 3.0}]))
            assert res.scores.shape == (n,) and np.isfinite(res.scores).all()


# ------------------------------------------------------------------------------------------ emergency brake
@pytest.mark.parametrize("ttc, speed, brake", [(1.5, 3.0, True), (2.0, 5.0, True), (2.1, 3.0, False),
                                               (1.0, 5.5, False), (math.inf, 0.0, False)])
def test_emergency_brake_trigger(ttc, speed, brake):
    assert needs_emergency_brake(ttc, speed) is brake
    assert needs_emergency_brake(ttc, speed, BrakeConfig(enabled=False)) is False


def test_brake_trajectory_follows_pdms_formula():
    ego = np.zeros(EGO_STATE_DIM)
    ego[S.X], ego[S.VX] = 10.0, 3.0
    assert correcting_velocity(ego) == pytest.approx(1.1 * (3.0 - 4.05))
    traj = brake_trajectory(ego, 80, DT)
    assert traj.shape == (81, EGO_STATE_DIM)
    np.testing.assert_allclose(traj[:, S.X], 10.0 + 1.1 * (3.0 - 4.05) * np.arange(81) * DT)
    ego[S.VX], ego[S.AX] = 0.1, 0.2
    assert correcting_velocity(ego) == pytest.approx(4.0 * -0.1 - 0.2)


def test_planner_brakes_for_a_collision_within_2s_at_low_speed():
    ego = np.zeros((21, EGO_STATE_DIM))
    ego[:, S.VX] = 4.0
    ego[:, S.X] = 4.0 * (np.arange(21) - 20) * DT
    planner = PDMClosedPlanner()
    planner.initialize(PlannerInitialization(ROAD, ROUTE, np.array([250.0, 0.0, 0.0])))

    def plan(x_obstacle: float):
        agents = frame([{"x": x_obstacle, "y": 0.0}])
        inp = PlannerInput(0, 0.0, ego, agents, {}, ROAD, ROUTE, np.array([250.0, 0.0, 0.0]))
        return planner.compute_trajectory(inp)

    near = plan(D + 2.588 + 2.25 + 0.3)  # 0.3 m ahead of the front bumper
    assert near.info["emergency_brake"] is True
    np.testing.assert_allclose(near.states[:, S.Y], 0.0)
    far = plan(60.0)
    assert far.info["emergency_brake"] is False and far.states.shape == (81, EGO_STATE_DIM)


# ------------------------------------------------------------------------------------------ route and centerline
def test_route_correction_and_dijkstra():
    lanes = [straight_lane(10, 0, 50, 0.0, 1, successors=(11,)), straight_lane(11, 50, 100, 0.0, 2, predecessors=(10,),
                                                                               successors=(12,)),
             straight_lane(12, 100, 150, 0.0, 3, predecessors=(11,))]
    rmap = RoadMap("test/chain", {ln.id: ln for ln in lanes},
                   {1: Roadblock(1, (10,)), 2: Roadblock(2, (11,)), 3: Roadblock(3, (12,))})
    # the ego starts one roadblock before the route: the backward search prepends it
    assert correct_route(rmap, (2, 3), np.array([10.0, 0.0, 0.0])) == (1, 2, 3)
    # a route that loops back is cut before the repeat; a gap is filled
    assert correct_route(rmap, (1, 2, 3, 2), np.array([10.0, 0.0, 0.0])) == (1, 2, 3)
    assert correct_route(rmap, (1, 3), np.array([10.0, 0.0, 0.0])) == (1, 2, 3)
    chain, found = dijkstra_lanes(rmap, 10, frozenset({10, 11, 12}), 3)
    assert chain == [10, 11, 12] and found
    chain, found = dijkstra_lanes(rmap, 10, frozenset({10, 11}), 3)
    assert chain == [10, 11] and not found
    path, ids, _ = build_centerline(rmap, (1, 2, 3), 10)
    assert ids == (10, 11, 12) and path.length == pytest.approx(150.0)


# ------------------------------------------------------------------------------------------ config
def test_config_from_the_yaml_and_clear_errors():
    from omegaconf import OmegaConf

    from sah_cli.confdir import conf_dir

    raw = OmegaConf.to_container(OmegaConf.load(conf_dir() / "planner" / "pdm_closed.yaml"))
    planner = build_pdm_planner(raw)
    assert planner.name == "pdm_closed" and isinstance(planner.scorer, PDMScorer)
    assert planner.cfg == planner_config_from_dict(raw)
    assert isinstance(build_pdm_planner({**raw, "scorer": "sah"}).scorer, SAHScorer)
    assert build_pdm_planner({**raw, "scorer": "sah"}).scorer.cfg == SAHScorerConfig()
    for bad, msg in (({"idm": {"decel_max": -1.0}}, "idm.decel_max"), ({"idm": {"bogus": 1}}, "bogus"),
                     ({"scorer": "nope"}, "unknown scorer"), ({"proposals": {"lateral_offsets": [0.0]}}, "centerline"),
                     ({"scorer": {"kind": "pdm", "ttc_weight": "x"}}, "ttc_weight")):
        with pytest.raises(SahError, match=msg):
            build_pdm_planner({**raw, **bad})


# ------------------------------------------------------------------------------------------ smoke
def test_planner_on_a_generated_scenario_returns_a_finite_8s_trajectory():
    from sah_cli.planners.pdm.bench import log_input
    from sah_cli.scenario.recipes import generate

    sc = generate("following_lane_with_lead", "test/following_lane_with_lead/000", 7)
    planner = PDMClosedPlanner()
    planner.initialize(PlannerInitialization(sc.map, sc.route, sc.goal, sc.dt))
    for k in (20, 21, 25):
        traj = planner.compute_trajectory(log_input(sc, k))
        assert traj.states.shape == (81, EGO_STATE_DIM) and traj.is_finite()
        assert traj.proposals.shape == (15, 41, 3)
        assert 0 <= traj.info["best"] < 15
    # the output starts where the ego is (on its path) and moves forwards
    d = np.hypot(*(traj.states[0, :2] - sc.ego[25, :2]))
    assert d < 1.5  # the best path may be an offset (1 m) path
