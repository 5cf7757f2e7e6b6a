"""Tests of the nuPlan / interPlan metrics on hand-built maps and runs, on both sides of every threshold."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sah_cli.map.model import Lane, RoadMap, Roadblock
from sah_cli.metrics import RESULT_KEYS, aggregate, comfort, evaluate, interplan, nuplan
from sah_cli.metrics.frames import build_index, ego_footprint, ego_frames, path_lookup
from sah_cli.scenario.scenario import HISTORY_STEPS, AgentTracks, Scenario
from sah_cli.sim.types import PACIFICA, AgentHistory, SimRun
from sah_cli.types import EGO_STATE_DIM, AgentType, StateIdx

DT = 0.1
W = 3.5  # lane width [m]
D = PACIFICA.rear_axle_to_center  # 1.461 m
HW = PACIFICA.half_width  # 1.1485 m
FRONT = PACIFICA.front_length  # rear axle -> front bumper
REAR = PACIFICA.rear_length  # rear axle -> rear bumper


# ---------------------------------------------------------------------------------------------- fixtures
def straight_lane(lid: int, x0: float, x1: float, y: float, rb: int, limit: float = 15.0, **kw) -> Lane:
    """A straight lane from x0 to x1 (either direction) at height y, centerline every 1 m."""
    n = int(abs(x1 - x0)) + 1
    x = np.linspace(x0, x1, n)
    sign = 1.0 if x1 > x0 else -1.0  # left of travel is +y when driving towards +x
    c = np.column_stack([x, np.full(n, y)])
    left = c + [0.0, sign * W / 2]
    right = c - [0.0, sign * W / 2]
    return Lane(id=lid, centerline=c, left_boundary=left, right_boundary=right, width=W, speed_limit=limit,
                roadblock=rb, **kw)


def road(limits=(15.0, 15.0), intersection: bool = False) -> RoadMap:
    """Two roadblocks of three lanes towards +x (y = 0, 3.5, 7; x 0-100 and 100-200) and one
    oncoming lane (y = -3.5, x 200 -> 0). Lanes 1-3 lead into 4-6. The road edge is at y = 8.75."""
    l1, l2 = limits
    lanes = [
        straight_lane(1, 0, 100, 0.0, 100, l1, left=2, successors=(4,)),
        straight_lane(2, 0, 100, W, 100, l1, left=3, right=1, successors=(5,)),
        straight_lane(3, 0, 100, 2 * W, 100, l1, right=2, successors=(6,)),
        straight_lane(4, 100, 200, 0.0, 101, l2, left=5, predecessors=(1,)),
        straight_lane(5, 100, 200, W, 101, l2, left=6, right=4, predecessors=(2,)),
        straight_lane(6, 100, 200, 2 * W, 101, l2, right=5, predecessors=(3,)),
        straight_lane(7, 200, 0, -W, 200, l1),
    ]
    rbs = {100: Roadblock(100, (3, 2, 1)), 101: Roadblock(101, (6, 5, 4)), 200: Roadblock(200, (7,))}
    inter = {}
    if intersection:
        from shapely.geometry import box

        inter = {1: box(0.0, -6.0, 200.0, 10.0)}
    return RoadMap(name="test/straight", lanes={ln.id: ln for ln in lanes}, roadblocks=rbs, intersections=inter)


@pytest.fixture(scope="module")
def road_map() -> RoadMap:
    return road()


@pytest.fixture(scope="module")
def index(road_map):
    return build_index(road_map)


def states(x, y=0.0, yaw=0.0, v=0.0, ax=0.0, ay=0.0, yaw_rate=0.0, yaw_acc=0.0) -> np.ndarray:
    """Ego states ``[T, S]`` from per-step columns (scalars broadcast over T = len(x))."""
    x = np.asarray(x, dtype=np.float64)
    out = np.zeros((len(x), EGO_STATE_DIM))
    for col, val in ((StateIdx.X, x), (StateIdx.Y, y), (StateIdx.YAW, yaw), (StateIdx.VX, v), (StateIdx.AX, ax),
                     (StateIdx.AY, ay), (StateIdx.YAW_RATE, yaw_rate), (StateIdx.YAW_ACC, yaw_acc)):
        out[:, col] = val
    return out


def drive(x0: float, v: float, T: int = 151, y: float = 0.0) -> np.ndarray:
    """Constant speed ``v`` along +x from rear-axle x0."""
    return states(x0 + v * DT * np.arange(T), y=y, v=v)


def agents(*tracks) -> AgentHistory:
    """AgentHistory from (type, (length, width), states [T, 5], valid [T] or None) tuples."""
    if not tracks:
        return AgentHistory(np.zeros(0), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 1, 5)), np.zeros((0, 1), bool))
    T = len(tracks[0][2])
    st = np.stack([np.asarray(t[2], dtype=np.float64) for t in tracks])
    valid = np.stack([np.ones(T, bool) if t[3] is None else np.asarray(t[3], bool) for t in tracks])
    size = np.array([[t[1][0], t[1][1], 1.5] for t in tracks])
    return AgentHistory(np.arange(1, len(tracks) + 1), np.array([int(t[0]) for t in tracks]), size,
                        np.where(valid[..., None], st, 0.0), valid)


def empty_agents(T: int) -> AgentHistory:
    return AgentHistory(np.zeros(0), np.zeros(0), np.zeros((0, 3)), np.zeros((0, T, 5)), np.zeros((0, T), bool))


def track(x, y, yaw=0.0, vx=0.0, vy=0.0, T: int | None = None) -> np.ndarray:
    """Agent states ``[T, 5]`` (box centre, global velocity)."""
    n = T or max(np.size(x), np.size(y))
    out = np.zeros((n, 5))
    for k, val in enumerate((x, y, yaw, vx, vy)):
        out[:, k] = val
    return out


def frames_of(index, ego):
    return ego_frames(index, ego, DT, PACIFICA)


def scenario_for(road_map: RoadMap, expert: np.ndarray, type_: str = "stopping_with_lead",
                 obstacles=None, expert_reference: np.ndarray | None = None) -> Scenario:
    """A Scenario whose expert log from t = 0 is ``expert`` (history extrapolated backwards)."""
    T = len(expert)
    v = expert[0, StateIdx.VX]
    hist = expert[:1].repeat(HISTORY_STEPS, axis=0)
    hist[:, StateIdx.X] = expert[0, StateIdx.X] - v * DT * np.arange(HISTORY_STEPS, 0, -1)
    log = np.concatenate([hist, expert])
    n = len(log)
    return Scenario(id=f"test/{type_}/0", type=type_, town="test", seed=0, duration_s=(T - 1) * DT, map=road_map,
                    ego=log, agents=AgentTracks.empty(n), light_groups=np.zeros(0, np.int64),
                    light_states=np.zeros((n, 0), np.uint8), route=(100, 101), goal=expert[-1, :3],
                    goal_lanes=(4,), expert_reference=expert[:, :3] if expert_reference is None else expert_reference,
                    obstacle_points=np.zeros((0, 2)) if obstacles is None else obstacles, early_stop=True)


def run_of(ego: np.ndarray, ag: AgentHistory | None = None) -> SimRun:
    return SimRun(ego=ego, agents=ag if ag is not None else empty_agents(len(ego)),
                  light_states=np.zeros((len(ego), 0), np.uint8), dt=DT)


# ---------------------------------------------------------------------------------------------- frames
def test_frames_lanes_and_common_flags(index):
    ego = np.concatenate([drive(10, 10, T=20), drive(40, 10, T=20, y=1.6)])  # then straddling lanes 1/2
    fr = frames_of(index, ego)
    assert fr.route[0] == (1,)
    assert fr.in_common[:20].all() and not fr.in_common[20:].any()
    # corners in devkit order FL, RL, RR, FR
    c = fr.corners[0]
    assert c[0, 0] > c[1, 0] and c[0, 1] > c[3, 1] and c[2, 1] < c[1, 1]
    # crossing from lane 1 into its successor 4 keeps a connected (common) corner set
    cross = frames_of(index, drive(90, 10, T=20))
    assert cross.in_common.all()
    assert cross.route[0] == (1,) and cross.route[-1] == (4,)
    # fully off the map: empty lanes, no crash
    off = frames_of(index, drive(10, 10, T=10, y=40.0))
    assert all(r == () for r in off.route) and not off.in_common.any()


def junction() -> RoadMap:
    """Lane 1 (x 0-50, 10 m/s) -> connectors 11 (straight, to lane 2: x 60-110, 20 m/s) and 12 (veering
    left to lane 3). The connectors have no limit of their own and overlap near their start."""
    def connector(lid, end, succ):
        c = np.column_stack([np.linspace(50, end[0], 11), np.linspace(0, end[1], 11)])
        h = np.arctan2(end[1], end[0] - 50)
        n = np.array([-np.sin(h), np.cos(h)]) * W / 2
        return Lane(id=lid, centerline=c, left_boundary=c + n, right_boundary=c - n, width=W, speed_limit=math.nan,
                    roadblock=300, predecessors=(1,), successors=(succ,), is_connector=True)

    lanes = [straight_lane(1, 0, 50, 0.0, 100, 10.0, successors=(11, 12)),
             connector(11, (60.0, 0.0), 2), connector(12, (60.0, 4.0), 3),
             straight_lane(2, 60, 110, 0.0, 101, 20.0, predecessors=(11,)),
             Lane(id=3, centerline=np.array([[60.0, 4.0], [100.0, 20.0]]), left_boundary=np.array([[59.3, 5.6],
                  [99.3, 21.6]]), right_boundary=np.array([[60.7, 2.4], [100.7, 18.4]]), width=W, speed_limit=20.0,
                  roadblock=102, predecessors=(12,))]
    rbs = {100: Roadblock(100, (1,)), 101: Roadblock(101, (2,)), 102: Roadblock(102, (3,)),
           300: Roadblock(300, (11, 12), is_connector=True)}
    return RoadMap(name="test/junction", lanes={ln.id: ln for ln in lanes}, roadblocks=rbs)


def test_connector_route_cleanup_and_speed_limit():
    m = junction()
    idx = build_index(m)
    fr = frames_of(idx, drive(40 - D, 10.0, T=31))  # centre from x = 40 to 70, straight through 11
    inside = [r for r in fr.route if r and m.lanes[r[0]].is_connector]
    assert inside and all(r == (11,) for r in inside)  # the overlapping connector 12 is cleaned away
    assert fr.route[0] == (1,) and fr.route[-1] == (2,)
    # on the connector the limit is the largest of the lanes around it (20 m/s), on lane 1 it is 10
    ego = drive(52 - D, 15.0, T=5)
    assert nuplan.speed_limit_compliance(m, frames_of(idx, ego)).score == 1.0
    assert nuplan.speed_limit_compliance(m, frames_of(idx, drive(52 - D, 21.0, T=5))).max_overspeed_mps == (
        pytest.approx(1.0))
    assert nuplan.speed_limit_compliance(m, frames_of(idx, drive(10, 15.0, T=5))).max_overspeed_mps == (
        pytest.approx(5.0))


# ---------------------------------------------------------------------------------------------- collisions
def _collide(index, ego, *tracks):
    fr = frames_of(index, ego)
    return nuplan.no_ego_at_fault_collisions(fr, agents(*tracks))


def test_rear_ended_is_not_at_fault(index):
    T = 40
    ego = drive(50, 5, T=T)
    # a faster car from behind: its front reaches the ego's rear bumper after ~1.5 s
    xc = 50 - REAR - 2.4 - 6.0 + 9.0 * DT * np.arange(T)
    res = _collide(index, ego, (AgentType.VEHICLE, (4.8, 2.0), track(xc, 0.0, vx=9.0), None))
    assert res.first_step[0] > 0 and res.kind[0] == nuplan.CollisionType.ACTIVE_REAR
    assert res.score == 1.0 and res.number_at_fault == 0 and res.number_of_collisions == 1


def test_hitting_stopped_car_is_at_fault(index):
    T = 40
    ego = drive(50, 10, T=T)
    res = _collide(index, ego, (AgentType.VEHICLE, (4.8, 2.0), track(np.full(T, 80.0), 0.0), None))
    assert res.kind[0] == nuplan.CollisionType.STOPPED_TRACK
    assert res.score == 0.0 and res.counts["vehicle"] == 1
    assert res.at_fault_steps.sum() == 1  # counted once, at the first contact


def test_stopped_ego_is_not_at_fault(index):
    T = 30
    ego = states(np.full(T, 50.0), v=0.0)
    xc = 50 + FRONT + 2.4 + 1.0 - 5.0 * DT * np.arange(T)  # a car reversing into the standing ego
    res = _collide(index, ego, (AgentType.VEHICLE, (4.8, 2.0), track(xc, 0.0, yaw=0.0, vx=-5.0), None))
    assert res.kind[0] == nuplan.CollisionType.STOPPED_EGO and res.score == 1.0


def test_cones_one_is_half_two_are_zero(index):
    T = 40
    ego = drive(50, 10, T=T)
    cone = (AgentType.TRAFFIC_CONE, (0.5, 0.5), track(np.full(T, 70.0), 0.5), None)
    assert _collide(index, ego, cone).score == 0.5
    cone2 = (AgentType.TRAFFIC_CONE, (0.5, 0.5), track(np.full(T, 75.0), -0.5), None)
    res = _collide(index, ego, cone, cone2)
    assert res.score == 0.0 and res.counts["object"] == 2


def test_pedestrian_hit_by_front_is_zero(index):
    T = 40
    ego = drive(50, 10, T=T)
    # crossing at 1.5 m/s, reaches the ego's lane as the bumper arrives
    yp = -4.0 + 1.5 * DT * np.arange(T)
    res = _collide(index, ego, (AgentType.PEDESTRIAN, (0.8, 0.8), track(78.0, yp, yaw=np.pi / 2, vy=1.5), None))
    assert res.kind[0] == nuplan.CollisionType.ACTIVE_FRONT
    assert res.score == 0.0 and res.counts["vru"] == 1


@pytest.mark.parametrize("ego_y, at_fault", [(0.0, False), (1.6, True)])
def test_lateral_collision_at_fault_only_when_straddling(index, ego_y, at_fault):
    T = 40
    ego = drive(50, 10, T=T, y=ego_y)
    xc = 50 + D + 10 * DT * np.arange(T)  # alongside the ego centre
    yc = ego_y + 4.5 - 1.0 * DT * np.arange(T)  # drifting into the ego from the left
    res = _collide(index, ego, (AgentType.VEHICLE, (4.8, 2.0), track(xc, yc, vx=10.0, vy=-1.0), None))
    assert res.kind[0] == nuplan.CollisionType.ACTIVE_LATERAL
    assert res.score == (0.0 if at_fault else 1.0)


def test_collision_score_table():
    assert nuplan.collision_score(0, 0, 0) == 1.0
    assert nuplan.collision_score(0, 0, 1) == 0.5
    assert nuplan.collision_score(0, 0, 2) == 0.0
    assert nuplan.collision_score(1, 0, 0) == 0.0 and nuplan.collision_score(0, 1, 0) == 0.0


# ---------------------------------------------------------------------------------------------- TTC
@pytest.mark.parametrize("gap, ttc, score", [(8.5, 0.9, 0.0), (9.5, 1.0, 1.0)])
def test_ttc_threshold(index, gap, ttc, score):
    T = 20
    ego = drive(50, 10, T=T)
    valid = np.zeros(T, bool)
    valid[5] = True
    x_front = 50 + 10 * DT * 5 + FRONT
    car = (AgentType.VEHICLE, (4.8, 2.0), track(np.full(T, x_front + gap + 2.4), 0.0), valid)
    fr = frames_of(index, ego)
    ag = agents(car)
    res = nuplan.time_to_collision_within_bound(fr, ag, nuplan.no_ego_at_fault_collisions(fr, ag))
    assert res.ttc[5] == pytest.approx(ttc) and np.isinf(np.delete(res.ttc, 5)).all()
    assert res.score == score


def test_ttc_ignores_tracks_behind_and_stopped_ego(index):
    T = 20
    ego = drive(50, 10, T=T)
    behind = (AgentType.VEHICLE, (4.8, 2.0), track(50 - 8 + 15 * DT * np.arange(T), 0.0, vx=15.0), None)
    fr = frames_of(index, ego)
    ag = agents(behind)
    assert nuplan.time_to_collision_within_bound(fr, ag, nuplan.no_ego_at_fault_collisions(fr, ag)).score == 1.0
    still = frames_of(index, states(np.full(T, 50.0)))
    ahead = agents((AgentType.VEHICLE, (4.8, 2.0), track(np.full(T, 50 + FRONT + 3.0), 0.0), None))
    res = nuplan.time_to_collision_within_bound(still, ahead, nuplan.no_ego_at_fault_collisions(still, ahead))
    assert np.isinf(res.ttc).all() and res.score == 1.0


@pytest.mark.parametrize("ego_y, score", [(0.0, 1.0), (1.6, 0.0)])
def test_ttc_crossing_track_only_counts_while_straddling(index, ego_y, score):
    T = 20
    ego = drive(50, 10, T=T, y=ego_y)
    valid = np.zeros(T, bool)
    valid[3] = True
    rear_x = 50 + 10 * DT * 3
    # 32 deg to the left of the heading (not "ahead"), moving across the ego's path
    cross = (AgentType.VEHICLE, (4.8, 2.0), track(np.full(T, rear_x + 8.0), ego_y + 5.0, yaw=-np.pi / 2, vy=-5.0),
             valid)
    fr = frames_of(index, ego)
    ag = agents(cross)
    assert nuplan.time_to_collision_within_bound(fr, ag, nuplan.no_ego_at_fault_collisions(fr, ag)).score == score


def test_ttc_zero_at_fault(index):
    T = 40
    ego = drive(50, 10, T=T)
    ag = agents((AgentType.VEHICLE, (4.8, 2.0), track(np.full(T, 80.0), 0.0), None))
    fr = frames_of(index, ego)
    coll = nuplan.no_ego_at_fault_collisions(fr, ag)
    res = nuplan.time_to_collision_within_bound(fr, ag, coll)
    assert res.min_ttc == 0.0 and res.score == 0.0


# ---------------------------------------------------------------------------------------------- drivable area
@pytest.mark.parametrize("outside, score", [(0.29, 1.0), (0.31, 0.0)])
def test_drivable_area_tolerance(index, outside, score):
    edge = 2 * W + W / 2  # 8.75 m
    ego = drive(50, 5, T=20, y=edge - HW + outside)
    res = nuplan.drivable_area_compliance(index, frames_of(index, ego))
    assert res.score == score and res.max_distance_m == pytest.approx(outside, abs=1e-6)


def test_drivable_area_inside_and_off_map(index):
    assert nuplan.drivable_area_compliance(index, frames_of(index, drive(50, 5, T=20))).score == 1.0
    assert nuplan.drivable_area_compliance(index, frames_of(index, drive(50, 5, T=20, y=30.0))).score == 0.0


# ---------------------------------------------------------------------------------------------- driving direction
@pytest.mark.parametrize("backward, score", [(1.9, 1.0), (5.9, 0.5), (6.1, 0.0)])
def test_driving_direction_thresholds(road_map, index, backward, score):
    # heading +x inside the oncoming lane 7 (towards -x). The devkit's window holds the frame and
    # the 10 before it, i.e. 11 per-frame progress values: `backward` metres per 11 frames.
    step = backward / 11
    ego = states(60 + step * np.arange(40), y=-W, v=step / DT)
    res = nuplan.driving_direction_compliance(road_map, frames_of(index, ego))
    assert res.score == score and res.min_progress_m == pytest.approx(-backward)


def test_driving_direction_forward_and_off_map(road_map, index):
    assert nuplan.driving_direction_compliance(road_map, frames_of(index, drive(20, 10))).score == 1.0
    assert nuplan.driving_direction_compliance(road_map, frames_of(index, drive(20, 10, y=40.0))).score == 1.0


# ---------------------------------------------------------------------------------------------- progress
def _progress(index, ego, expert):
    ego_p = frames_of(index, ego).path
    ex = path_lookup(index, ego_footprint(expert)[0])
    return nuplan.ego_progress_along_expert_route(index, ego_p, ex)


@pytest.mark.parametrize("ego_m, making", [(19.0, 0.0), (21.0, 1.0)])
def test_making_progress_threshold(index, ego_m, making):
    expert = drive(20, 10, T=101)  # 100 m, crossing from roadblock 100 into 101
    ego = drive(20, ego_m / 10, T=101)
    res = _progress(index, ego, expert)
    assert res.expert_m == pytest.approx(100.0) and res.ego_m == pytest.approx(ego_m)
    assert res.ratio == pytest.approx(ego_m / 100.0)
    assert nuplan.ego_is_making_progress(res.ratio) == making


def test_progress_floor_backwards_and_off_map(index):
    expert = drive(20, 10, T=101)
    back1 = states(60 - 0.01 * np.arange(101))  # 1 m backwards: floored to 2 m of progress
    assert _progress(index, back1, expert).ratio == pytest.approx(0.02)
    back3 = states(60 - 0.03 * np.arange(101))
    assert _progress(index, back3, expert).ratio == 0.0
    off = drive(20, 10, T=101, y=40.0)
    res = _progress(index, off, expert)
    assert res.ego_m == 0.0 and res.ratio == pytest.approx(0.02)
    # no lane under the expert at all: the planner gets the score
    assert _progress(index, drive(20, 1), off).ratio == 1.0


def test_progress_skips_roadblocks(index):
    # expert over lanes 1 -> 4; an ego jumping straight into roadblock 101 still gets its progress
    expert = drive(20, 10, T=101)
    ego = np.concatenate([drive(20, 10, T=5), drive(150, 10, T=5)])
    res = _progress(index, ego, expert)
    assert res.ego_m == pytest.approx(4.0 + (150 - 24) + 4.0)


# ---------------------------------------------------------------------------------------------- speed limit
def test_speed_limit(road_map, index):
    under = nuplan.speed_limit_compliance(road_map, frames_of(index, drive(10, 14.9, T=51)))
    assert under.score == 1.0 and under.max_overspeed_mps == 0.0
    over = nuplan.speed_limit_compliance(road_map, frames_of(index, drive(10, 16.0, T=51)))
    assert over.max_overspeed_mps == pytest.approx(1.0)
    assert over.score == pytest.approx(1.0 - 51 * 1.0 * DT / (2.23 * 50 * DT))
    much = nuplan.speed_limit_compliance(road_map, frames_of(index, drive(10, 15.0 + 2.3, T=51)))
    assert much.score == 0.0
    no_limit = road((math.nan, math.nan))
    idx = build_index(no_limit)
    assert nuplan.speed_limit_compliance(no_limit, frames_of(idx, drive(10, 30.0, T=51))).score == 1.0
    off = nuplan.speed_limit_compliance(road_map, frames_of(index, drive(10, 30.0, T=51, y=40.0)))
    assert off.score == 1.0


# ---------------------------------------------------------------------------------------------- comfort
def test_savgol_matches_scipy_reference_values():
    # values from scipy's savgol_filter / savgol_coeffs documentation
    y = comfort.savgol_filter(np.array([2, 2, 5, 2, 1, 0, 1, 4, 9.0]), 5, 2)
    np.testing.assert_allclose(y, [1.65714286, 3.17142857, 3.54285714, 2.85714286, 0.65714286, 0.17142857,
                                   1.0, 4.0, 9.0], atol=1e-6)
    np.testing.assert_allclose(comfort.savgol_coeffs(5, 2, pos=3), [-0.14285714, 0.17142857, 0.34285714,
                                                                   0.37142857, 0.25714286], atol=1e-6)
    np.testing.assert_allclose(comfort.savgol_coeffs(4, 2, pos=3, deriv=1), [0.45, -0.85, -0.65, 1.05], atol=1e-9)
    # polynomials up to the fit order are reproduced exactly (derivatives scaled by delta)
    t = np.arange(30) * 0.1
    np.testing.assert_allclose(comfort.savgol_filter(t**2, 5, 2, deriv=1, delta=0.1), 2 * t, atol=1e-9)
    np.testing.assert_allclose(comfort.savgol_filter(t**2, 5, 3, deriv=2, delta=0.1), 2.0, atol=1e-6)
    # even windows: interior samples are the fit half a sample later (scipy's convention)
    lin = comfort.savgol_filter(np.arange(20.0), 8, 2)
    np.testing.assert_allclose(lin[:4], np.arange(4.0), atol=1e-9)
    np.testing.assert_allclose(lin[4:16], np.arange(4.0, 16.0) + 0.5, atol=1e-9)


def _comfort(ego):
    return comfort.ego_is_comfortable(ego, DT, PACIFICA)


@pytest.mark.parametrize("ax, ok", [(2.39, True), (2.41, False), (-4.04, True), (-4.06, False)])
def test_comfort_lon_accel(ax, ok):
    res = _comfort(states(np.arange(151.0), ax=ax))
    assert res.checks["lon_accel"] is ok and res.score == float(ok)


@pytest.mark.parametrize("ay, ok", [(4.88, True), (4.90, False), (-4.90, False)])
def test_comfort_lat_accel(ay, ok):
    res = _comfort(states(np.arange(151.0), ay=ay))
    assert res.checks["lat_accel"] is ok and res.score == float(ok)


@pytest.mark.parametrize("rate, ok", [(0.94, True), (0.96, False)])
def test_comfort_yaw_rate_from_poses(rate, ok):
    t = np.arange(151) * DT
    yaw = np.angle(np.exp(1j * rate * t))  # wrapped headings: the metric unwraps them
    res = _comfort(states(np.arange(151.0), yaw=yaw, yaw_rate=0.0))  # the state column is not used
    assert res.checks["yaw_rate"] is ok and res.checks["yaw_accel"]
    assert res.extremes["yaw_rate"] == pytest.approx(rate)


def _bump(T: int = 151, width: int = 12) -> np.ndarray:
    """A smooth bump of unit height in the middle of the run."""
    u = np.clip((np.arange(T) - T // 2) / width + 0.5, 0.0, 1.0)
    return 0.5 * (1 - np.cos(2 * np.pi * u))


@pytest.mark.parametrize("check, bound, column, offset, period", [
    ("lon_jerk", comfort.MAX_ABS_LON_JERK, StateIdx.AX, 0.0, 1.8),
    # the offset keeps |a| away from 0 and the lateral acceleration below its bound
    ("jerk", comfort.MAX_ABS_JERK, StateIdx.AY, 2.45, 1.2),
])
def test_comfort_jerks_on_both_sides(check, bound, column, offset, period):
    # the filters are linear: scale an oscillation so that its jerk lands just below / above the bound
    wave = np.sin(2 * np.pi * np.arange(151) * DT / period)

    def make(scale):
        ego = states(np.arange(151.0))
        ego[:, column] = offset + scale * wave
        return _comfort(ego)

    unit = make(1.0).extremes[check]
    below, above = make(0.995 * bound / unit), make(1.005 * bound / unit)
    assert below.checks[check] and not above.checks[check]
    assert below.checks["lon_accel"] and below.checks["lat_accel"] and above.checks["lat_accel"]


def test_comfort_yaw_accel_on_both_sides():
    def make(scale):
        return _comfort(states(np.arange(151.0), yaw=scale * _bump(width=20)))

    unit = make(1.0).extremes["yaw_accel"]
    below = make(0.995 * comfort.MAX_ABS_YAW_ACCEL / unit)
    above = make(1.005 * comfort.MAX_ABS_YAW_ACCEL / unit)
    assert below.checks["yaw_accel"] and not above.checks["yaw_accel"]


def test_comfort_lon_accel_includes_rotation_terms():
    # centre acceleration = AX + d (yaw_rate^2 + yaw_acc) along the body axis
    res = _comfort(states(np.arange(151.0), ax=2.0, yaw_rate=0.5))
    assert res.extremes["max_lon_accel"] == pytest.approx(2.0 + D * 0.25)
    assert _comfort(states(np.arange(3.0))).score == 1.0  # too short to judge


# ---------------------------------------------------------------------------------------------- interPlan
def test_lane_change_score_table():
    assert interplan.lane_change_score(0, 0) == 1.0
    assert interplan.lane_change_score(0, 1) == 0.5
    assert interplan.lane_change_score(2, 1) == 0.5
    assert interplan.lane_change_score(2, 0) == 1.0 and interplan.lane_change_score(1, 1) == 0.0
    assert interplan.lane_change_score(None, 0) == interplan.UNDEFINED_INITIAL_SCORE == 0.2607


def test_lane_change_counts_and_neighbours(road_map):
    assert interplan.adjacent_lanes(road_map, 2) == (3, 1)
    assert interplan.adjacent_lanes(road_map, 1) == (2, None)
    assert interplan.lane_change_count(road_map, 1, 3) == 2
    assert interplan.lane_change_count(road_map, 1, 1) == 0
    assert interplan.lane_change_count(road_map, 1, 5) is None  # another roadblock


def _lcg(index, ego, expert):
    fr = frames_of(index, ego)
    ex = path_lookup(index, ego_footprint(expert)[0])
    return interplan.lane_changes_to_goal(index.map, list(fr.route), list(ex.route))


def test_lane_changes_to_goal_runs(index):
    T = 101
    expert = drive(20, 10, T=T, y=2 * W)  # expert in the leftmost lane (3 -> 6)
    stay = _lcg(index, drive(20, 10, T=T), expert)
    assert (stay.initial, stay.final, stay.score) == (2.0, 2.0, 0.0)
    # one lane change to the left, then on
    y = np.where(np.arange(T) < 30, 0.0, W)
    half = _lcg(index, states(20 + np.arange(T), y=y, v=10.0), expert)
    assert (half.initial, half.final, half.score) == (2.0, 1.0, 0.5)
    same = _lcg(index, expert, expert)
    assert same.score == 1.0 and same.final == 0.0
    # starting in the oncoming lane: the initial count is undefined
    undefined = _lcg(index, np.concatenate([drive(20, 10, T=10, y=-W), drive(29, 10, T=T - 10)]), expert)
    assert math.isnan(undefined.initial) and undefined.score == interplan.UNDEFINED_INITIAL_SCORE


@pytest.mark.parametrize("ratio, score", [(0.49, 0.0), (0.51, 1.0)])
def test_ego_sorts_obstacle(ratio, score):
    xy = np.column_stack([np.linspace(0, 100, 101), np.zeros(101)])
    res = interplan.ego_sorts_obstacle(xy, np.array([[30.0, 1.0], [50.0, -1.0]]), ratio)
    assert res.required_ratio == pytest.approx(0.5) and res.score == score
    assert interplan.ego_sorts_obstacle(xy, np.zeros((0, 2)), 0.0).score == 1.0


# ---------------------------------------------------------------------------------------------- aggregation
def _scores(**kw):
    base = {k: 1.0 for k in aggregate.INTERPLAN_SCORED}
    base.update(kw)
    return base


def test_nuplan_aggregator():
    s = _scores(ego_progress_along_expert_route=0.5, time_to_collision_within_bound=0.0,
                speed_limit_compliance=0.75, ego_is_comfortable=1.0, lane_changes_to_goal=0.0)
    expected = (5 * 0.5 + 5 * 0.0 + 4 * 0.75 + 2 * 1.0) / 16
    assert aggregate.nuplan_score(s) == pytest.approx(expected)  # interPlan-only metrics ignored
    assert aggregate.nuplan_score({**s, "no_ego_at_fault_collisions": 0.5}) == pytest.approx(0.5 * expected)
    for m in aggregate.NUPLAN_MULTIPLIERS:
        assert aggregate.nuplan_score({**s, m: 0.0}) == 0.0
    assert sum(aggregate.NUPLAN_WEIGHTS.values()) == 16


def test_interplan_aggregator_per_type():
    s = _scores(ego_progress_along_expert_route=0.5, lane_changes_to_goal=0.5, driving_direction_compliance=0.0,
                ego_sorts_obstacle=1.0)
    # lane-change types: driving direction multiplies, weights 5/5/4/4/2 (sum 20)
    assert aggregate.interplan_score(s, "high_traffic_density") == 0.0
    s_ok = {**s, "driving_direction_compliance": 1.0}
    lane_change = (5 * 0.5 + 5 + 4 * 0.5 + 4 + 2) / 20
    assert aggregate.interplan_score(s_ok, "high_traffic_density") == pytest.approx(lane_change)
    # construction / accident / nudge / overtake: driving direction weighted 1 (sum 21), ego_sorts multiplies
    for t in ("construction_zone", "accident_zone", "nudge", "overtake"):
        assert aggregate.interplan_score(s, t) == pytest.approx((5 * 0.5 + 5 + 4 * 0.5 + 4 + 2 + 0.0) / 21)
        assert aggregate.interplan_score({**s, "ego_sorts_obstacle": 0.0}, t) == 0.0
    # jaywalker: the four nuPlan multipliers and ego_sorts
    assert aggregate.interplan_score(s, "jaywalker") == 0.0
    assert aggregate.interplan_score(s_ok, "jaywalker") == pytest.approx(lane_change)
    assert aggregate.interplan_score({**s_ok, "ego_sorts_obstacle": 0.0}, "jaywalker") == 0.0
    assert not aggregate.uses_ego_sorts("low_traffic_density") and aggregate.uses_ego_sorts("jaywalker")


# ---------------------------------------------------------------------------------------------- evaluate
@pytest.mark.parametrize("benchmark, type_", [("nuplan", "stopping_with_lead"), ("interplan", "medium_traffic_density"),
                                              ("interplan", "construction_zone"), ("interplan", "jaywalker")])
def test_perfect_replay_scores_one(road_map, benchmark, type_):
    expert = drive(30, 10)  # 15 s from lane 1 into lane 4
    sc = scenario_for(road_map, expert, type_, obstacles=np.array([[90.0, 1.0]]))
    out = evaluate(sc, run_of(sc.ego[HISTORY_STEPS:]), benchmark=benchmark)
    assert list(out) == list(RESULT_KEYS)
    scored = aggregate.INTERPLAN_SCORED if benchmark == "interplan" else aggregate.NUPLAN_SCORED
    for k in scored:
        if k == "ego_sorts_obstacle" and not aggregate.uses_ego_sorts(type_):
            assert math.isnan(out[k])
        else:
            assert out[k] == 1.0, k
    assert out["score"] == 1.0
    assert out["ego_progress_m"] == pytest.approx(150.0) and out["number_of_collisions"] == 0.0
    if benchmark == "nuplan":
        assert math.isnan(out["lane_changes_to_goal"]) and math.isnan(out["ego_sorts_obstacle"])


def test_evaluate_failures_and_off_map(road_map):
    expert = drive(30, 10)
    sc = scenario_for(road_map, expert, "construction_zone", obstacles=np.array([[120.0, 1.0]]))
    stopped = states(np.full(151, 30.0))  # never moves: no progress, does not get past the cones
    out = evaluate(sc, run_of(stopped), benchmark="interplan")
    assert out["ego_is_making_progress"] == 0.0 and out["ego_sorts_obstacle"] == 0.0 and out["score"] == 0.0
    off = drive(30, 10, y=60.0)
    out = evaluate(sc, run_of(off), benchmark="interplan")
    assert out["drivable_area_compliance"] == 0.0 and out["score"] == 0.0
    assert all(isinstance(v, float) for v in out.values())
    with pytest.raises(ValueError, match="benchmark"):
        evaluate(sc, run_of(expert), benchmark="carla")


def test_evaluate_many_agents(road_map):
    # 40 agents over 151 steps (the cost of `evaluate` is measured by `make bench`, not here)
    rng = np.random.default_rng(0)
    T, N = 151, 40
    expert = drive(30, 10)
    sc = scenario_for(road_map, expert, "medium_traffic_density")
    x0 = rng.uniform(0, 190, N)
    lanes_y = rng.choice([-W, 0.0, W, 2 * W], N)
    v = rng.uniform(0, 12, N)
    t = np.arange(T) * DT
    st = np.zeros((N, T, 5))
    st[..., 0] = x0[:, None] + v[:, None] * t[None]
    st[..., 1] = lanes_y[:, None]
    st[..., 3] = v[:, None]
    ag = AgentHistory(np.arange(N), np.zeros(N, np.int64), np.tile([4.8, 2.0, 1.5], (N, 1)), st, np.ones((N, T), bool))
    run = run_of(sc.ego[HISTORY_STEPS:], ag)
    out = evaluate(sc, run, benchmark="interplan")
    assert tuple(out) == RESULT_KEYS and all(isinstance(v, float) for v in out.values())
    again = evaluate(sc, run, benchmark="interplan")
    assert {k: v for k, v in again.items() if v == v} == {k: v for k, v in out.items() if v == v}
    # the agents are seen: a finite time to collision, which an empty road does not have
    assert math.isfinite(out["min_ttc_s"])
    assert evaluate(sc, run_of(sc.ego[HISTORY_STEPS:]), benchmark="interplan")["min_ttc_s"] == math.inf
