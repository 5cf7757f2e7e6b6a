"""Closed-loop observations: log replay, nuPlan IDM agents, interPlan behaviours, scripted pedestrians."""

from __future__ import annotations

import numpy as np
import shapely
import pytest

from sah_cli.geometry import box_corners, boxes_overlap
from sah_cli.map.model import Lane, RoadMap, Roadblock
from sah_cli.scenario.scenario import HISTORY_STEPS, AgentTracks, Scenario
from sah_cli.sim.idm import IDMConfig, ego_box, idm_acceleration
from sah_cli.sim.observations import build_observation
from sah_cli.sim.types import PACIFICA
from sah_cli.types import EGO_STATE_DIM, AgentType, Behavior, LightState, StateIdx

DT = 0.1
WIDTH = 3.5


# ---------------------------------------------------------------------------- hand-built worlds
def straight_lane(lid: int, y: float, x0: float, x1: float, rb: int, limit: float = 10.0, **kw) -> Lane:
    xs = np.arange(x0, x1 + 1e-9, 0.5)
    c = np.column_stack([xs, np.full(len(xs), y)])
    return Lane(id=lid, centerline=c, left_boundary=c + [0.0, WIDTH / 2], right_boundary=c - [0.0, WIDTH / 2],
                width=WIDTH, speed_limit=limit, roadblock=rb, **kw)


def two_lane_road(limit: float = 10.0) -> RoadMap:
    """Lane 1 (y = 0) and its left neighbour lane 2 (y = 3.5), 0 <= x <= 600, one roadblock."""
    lanes = {1: straight_lane(1, 0.0, 0.0, 600.0, 100, limit, left=2),
             2: straight_lane(2, WIDTH, 0.0, 600.0, 100, limit, right=1)}
    return RoadMap("two_lane", lanes, {100: Roadblock(100, (2, 1))})


def junction_road() -> RoadMap:
    """Lane 1 (x 0-100) -> signalised connector 3 (x 100-120, light group 7) -> lane 4 (x 120-400);
    plus an unconnected parallel lane 9 (y = 20) where the ego waits out of the way."""
    lanes = {
        1: straight_lane(1, 0.0, 0.0, 100.0, 100, successors=(3,)),
        3: straight_lane(3, 0.0, 100.0, 120.0, 101, predecessors=(1,), successors=(4,), is_connector=True,
                         light_group=7),
        4: straight_lane(4, 0.0, 120.0, 400.0, 102, predecessors=(3,)),
        9: straight_lane(9, 20.0, 0.0, 400.0, 200),
    }
    rbs = {100: Roadblock(100, (1,)), 101: Roadblock(101, (3,), is_connector=True), 102: Roadblock(102, (4,)),
           200: Roadblock(200, (9,))}
    return RoadMap("junction", lanes, rbs)


def num_steps(duration: float) -> int:
    return HISTORY_STEPS + int(round(duration / DT)) + 1


def ego_log(n: int, x0: float, y0: float = 0.0, yaw: float = 0.0, v: float = 0.0) -> np.ndarray:
    """``[n, S]`` rear-axle states at constant velocity, t = 0 at index HISTORY_STEPS."""
    t = (np.arange(n) - HISTORY_STEPS) * DT
    ego = np.zeros((n, EGO_STATE_DIM))
    ego[:, StateIdx.X] = x0 + v * t * np.cos(yaw)
    ego[:, StateIdx.Y] = y0 + v * t * np.sin(yaw)
    ego[:, StateIdx.YAW] = yaw
    ego[:, StateIdx.VX] = v
    return ego


def agent(n: int, x: float, y: float, yaw: float = 0.0, v: float = 0.0, kind: AgentType = AgentType.VEHICLE,
          size=(4.8, 2.0, 1.6), behavior: Behavior = Behavior.DEFAULT, lanes=(), valid=None, trigger=np.nan,
          ped_path=(np.nan,) * 4, cross_time=np.nan) -> dict:
    """One track at constant velocity (box centre), as the columns of :class:`AgentTracks`."""
    t = (np.arange(n) - HISTORY_STEPS) * DT
    states = np.column_stack([x + v * t * np.cos(yaw), y + v * t * np.sin(yaw), np.full(n, yaw),
                              np.full(n, v * np.cos(yaw)), np.full(n, v * np.sin(yaw))])
    return dict(types=int(kind), size=size, states=states, valid=np.ones(n, bool) if valid is None else valid,
                behavior=int(behavior), lanes=tuple(lanes), trigger_distance=trigger, ped_path=ped_path,
                cross_time=cross_time)


def make(road_map: RoadMap, ego: np.ndarray, agents: list[dict], **kw) -> Scenario:
    """A Scenario from an ego log and agent columns; ``route``, ``light_groups``, ``behavior``, ``seed``."""
    n = len(ego)
    if agents:
        cols = {k: [a[k] for a in agents] for k in agents[0]}
        tracks = AgentTracks(ids=np.arange(1, len(agents) + 1), types=cols["types"], size=cols["size"],
                             states=np.stack(cols["states"]), valid=np.stack(cols["valid"]),
                             behavior=cols["behavior"], lanes=tuple(cols["lanes"]),
                             trigger_distance=cols["trigger_distance"], ped_path=cols["ped_path"],
                             cross_time=cols["cross_time"])
    else:
        tracks = AgentTracks.empty(n)
    groups = kw.pop("light_groups", ())
    return Scenario(id="test/x/000", type="test", town="boston", seed=kw.pop("seed", 0),
                    duration_s=(n - HISTORY_STEPS - 1) * DT, map=road_map, ego=ego, agents=tracks,
                    light_groups=np.array(groups, np.int64),
                    light_states=np.full((n, len(groups)), LightState.GREEN, np.uint8), route=kw.pop("route", (100,)),
                    goal=ego[-1, :3], goal_lanes=(), expert_reference=ego[HISTORY_STEPS:, :3],
                    obstacle_points=np.zeros((0, 2)), agent_behavior=kw.pop("behavior", Behavior.DEFAULT))


def run(obs, sc: Scenario, steps: int | None = None, lights=None, ego=None) -> list:
    """Frames at iterations 0..steps, the ego replaying ``ego`` (default: its log)."""
    ego = sc.ego if ego is None else ego
    steps = sc.num_steps - HISTORY_STEPS - 1 if steps is None else steps
    obs.initialize(sc)
    frames = [obs.observe()]
    for k in range(steps):
        obs.advance(ego[HISTORY_STEPS + k], lights(k) if lights is not None else sc.light_state_at(HISTORY_STEPS + k))
        frames.append(obs.observe())
    return frames


def state_of(frame, agent_id: int) -> np.ndarray | None:
    m = frame.ids == agent_id
    return frame.states[m][0] if m.any() else None


# ---------------------------------------------------------------------------- tests
def test_unknown_observation_names_the_valid_ones():
    with pytest.raises(ValueError, match="valid observations: nonreactive, reactive, interplan"):
        build_observation("smart")
    assert build_observation("reactive", config={"headway": 2.0}).cfg.headway == 2.0
    assert build_observation("nonreactive", config={"headway": 2.0}).name == "nonreactive"


def test_idm_kernel_matches_the_formula():
    cfg = IDMConfig()
    acc = idm_acceleration(np.array([5.0, 10.0, 10.0]), np.array([12.0, 10.0, 10.0]), np.array([np.inf, np.inf, 5.0]),
                           np.zeros(3), cfg)
    assert acc[0] == pytest.approx(1.0 - (5.0 / 12.0) ** 4)
    assert acc[1] == pytest.approx(0.0)
    assert acc[2] == -2.0  # clipped at the comfortable deceleration
    # nuPlan's IDMPolicy: s* is not clamped (here below s0 behind a much faster lead), the gap is
    # floored at s0 = 1 m
    v, v_lead, gap = 2.0, 12.0, 3.0
    s_star = 1.0 + v * 1.5 + v * (v - v_lead) / (2.0 * np.sqrt(2.0))
    assert s_star < 1.0
    got = idm_acceleration(np.array([v]), np.array([10.0]), np.array([gap]), np.array([v_lead]), cfg)[0]
    assert got == pytest.approx(1.0 - (v / 10.0) ** 4 - (s_star / gap) ** 2)
    close = idm_acceleration(np.array([0.5, 0.5]), np.array([10.0, 10.0]), np.array([0.2, 1.0]), np.zeros(2), cfg)
    assert close[0] == close[1]


def test_nonreactive_replays_the_log_exactly():
    n = num_steps(6.0)
    walk = np.zeros(n, bool)
    walk[40:] = True
    sc = make(two_lane_road(), ego_log(n, 10.0, v=8.0), [
        agent(n, 40.0, 0.0, v=9.0, lanes=(1,)),
        agent(n, 60.0, 3.5, v=0.0, kind=AgentType.TRAFFIC_CONE, size=(0.5, 0.5, 0.5)),
        agent(n, 80.0, -3.0, 1.57, v=1.0, kind=AgentType.PEDESTRIAN, size=(0.8, 0.9, 1.8), valid=walk, trigger=50.0,
              ped_path=(80.0, -3.0, 80.0, 6.0), cross_time=9.0),
    ])
    frames = run(build_observation("nonreactive"), sc)
    assert len(frames) == n - HISTORY_STEPS
    standing = sc.agents.states.copy()
    standing[2, :, 3:5] = 0.0  # interPlan reports its scripted pedestrians with velocity 0
    for k, fr in enumerate(frames):
        t = HISTORY_STEPS + k
        m = sc.agents.valid[:, t]
        np.testing.assert_array_equal(fr.ids, sc.agents.ids[m])
        np.testing.assert_array_equal(fr.states, standing[m, t])
    assert 3 not in frames[0].ids and 3 in frames[-1].ids  # the scripted pedestrian where the log has it
    assert np.abs(sc.agents.states[2, -1, 3:5]).max() > 0.9  # (the log has it walking)


def test_reactive_agent_follows_its_lane_at_the_speed_limit():
    n = num_steps(15.0)
    sc = make(two_lane_road(limit=12.0), ego_log(n, 0.0, WIDTH, v=11.0), [agent(n, 20.0, 0.0, v=5.0, lanes=(1,))])
    frames = run(build_observation("reactive"), sc)
    st = np.array([state_of(fr, 1) for fr in frames])
    speed = np.hypot(st[:, 3], st[:, 4])
    assert speed[1] == pytest.approx(5.0 + DT * (1.0 - (5.0 / 12.0) ** 4))
    assert np.all(np.diff(speed) > 0) and 11.0 < speed[-1] <= 12.0
    np.testing.assert_allclose(st[:, 1], 0.0, atol=1e-9)  # on the centerline
    np.testing.assert_allclose(st[:, 2], 0.0, atol=1e-9)
    # progress is the forward-Euler integral of the speed
    np.testing.assert_allclose(np.diff(st[:, 0]), speed[:-1] * DT, atol=1e-9)


def chain_road(k: int = 14, seg: float = 30.0, limit: float = 15.0) -> RoadMap:
    """``k`` lanes of ``seg`` metres end to end along y = 0 (ids 1..k), each its own roadblock."""
    lanes = {i + 1: straight_lane(i + 1, 0.0, i * seg, (i + 1) * seg, 100 + i, limit,
                                  predecessors=(i,) if i else (), successors=(i + 2,) if i < k - 1 else ())
             for i in range(k)}
    return RoadMap("chain", lanes, {100 + i: Roadblock(100 + i, (i + 1,)) for i in range(k)})


def test_reactive_agent_treats_the_end_of_its_path_as_a_stopped_obstacle():
    # nuPlan's agent plans its route lane by lane, keeping 20 m + v_target x 1.5 s ahead, and on a
    # free road its lead is the end of that path at speed 0: on short lanes it cruises well below
    # the limit. Its initial speed is the norm of its logged velocity, whatever its direction.
    n = num_steps(20.0)
    car = agent(n, 10.0, 0.0, yaw=0.0, v=12.0, lanes=tuple(range(1, 15)))
    car["states"][:, 4] = 3.0  # a lateral velocity component: the start speed is hypot(12, 3)
    sc = make(chain_road(), ego_log(n, 0.0, 20.0, v=10.0), [car], route=(100,))
    obs = build_observation("reactive")
    frames = run(obs, sc)
    v = np.array([np.hypot(*state_of(fr, 1)[3:5]) for fr in frames])
    assert v[0] == pytest.approx(np.hypot(12.0, 3.0))
    assert np.all(v[100:] < 11.0) and np.all(v[100:] > 8.0)  # the limit is 15 m/s
    assert obs._paths.length[0] - obs._s[0] >= 20.0 + 15.0 * 1.5 - 1.0
    # a path that ends at the map edge is no obstacle (the agent leaves the scene there)
    sc = make(two_lane_road(limit=15.0), ego_log(n, 0.0, WIDTH, v=10.0), [agent(n, 10.0, 0.0, v=12.0, lanes=(1,))])
    v_edge = np.array([np.hypot(*state_of(fr, 1)[3:5]) for fr in run(build_observation("reactive"), sc)])
    assert v_edge[-1] > 14.0


def test_reactive_lead_gap_is_measured_from_the_footprint_and_replayed_leads_stand():
    # nuPlan: the distance to the lead is taken from the agent's projected footprint (its box plus
    # v x headway ahead), and a lead that is not an IDM agent or the ego (here a replayed cyclist
    # riding away at 5 m/s) counts as standing
    n = num_steps(2.0)
    car = agent(n, 20.0, 0.0, v=10.0, lanes=(1,))
    bike = agent(n, 80.0, 0.0, v=5.0, kind=AgentType.BICYCLE, size=(2.0, 0.8, 1.5))
    sc = make(two_lane_road(limit=15.0), ego_log(n, 0.0, WIDTH, v=10.0), [car, bike])
    frames = run(build_observation("reactive"), sc, steps=1)
    acc = (np.hypot(*state_of(frames[1], 1)[3:5]) - 10.0) / DT
    bumper_gap = (80.0 - 1.0) - (20.0 + 2.4)
    cfg = IDMConfig()
    expected = idm_acceleration(np.array([10.0]), np.array([15.0]), np.array([bumper_gap - 10.0 * 1.5]),
                                np.zeros(1), cfg)[0]
    assert acc == pytest.approx(expected, abs=1e-9)
    assert -1.0 < expected < -0.5  # (with the cyclist's speed, or from the bumper, it would not brake)
    for gap, v_lead in ((bumper_gap - 15.0, 5.0), (bumper_gap, 0.0)):
        other = idm_acceleration(np.array([10.0]), np.array([15.0]), np.array([gap]), np.array([v_lead]), cfg)[0]
        assert other > expected + 0.5


def test_reactive_agent_stops_behind_a_stopped_ego():
    n = num_steps(25.0)
    sc = make(two_lane_road(), ego_log(n, 150.0), [agent(n, 60.0, 0.0, v=10.0, lanes=(1,))])
    frames = run(build_observation("reactive"), sc)
    ego_rear = 150.0 - PACIFICA.rear_length
    fronts = np.array([state_of(fr, 1)[0] + 2.4 for fr in frames])
    assert np.all(fronts < ego_rear)  # never touches the ego
    last = state_of(frames[-1], 1)
    assert np.hypot(last[3], last[4]) < 0.05
    assert 1.0 - 0.05 <= ego_rear - fronts[-1] <= 3.0  # IDM's minimum gap s0 = 1 m


def test_reactive_agent_stops_at_a_red_connector_and_goes_on_green():
    n = num_steps(30.0)
    sc = make(junction_road(), ego_log(n, 100.0, 20.0), [agent(n, 40.0, 0.0, v=8.0, lanes=(1, 3, 4))],
              route=(200,), light_groups=(7,))
    green_at = 150  # iteration

    def lights(k):
        return {7: LightState.RED if k < green_at else LightState.GREEN}

    frames = run(build_observation("reactive"), sc, lights=lights)
    x = np.array([state_of(fr, 1)[0] for fr in frames])
    v = np.array([np.hypot(*state_of(fr, 1)[3:5]) for fr in frames])
    front = x + 2.4
    assert front[:green_at + 1].max() <= 100.0 - 0.9  # waits before the connector start (s0 = 1 m)
    # nuPlan measures the gap from the agent's footprint (its box + v x 1.5 s): it creeps up to the line
    assert np.all(np.diff(v[40:green_at + 1]) < 0) and v[green_at] < 0.3 and front[green_at] > 97.5
    assert front[-1] > 125.0  # through the junction after the green


def test_agents_beyond_100m_are_removed_for_good():
    n = num_steps(8.0)
    sc = make(two_lane_road(), ego_log(n, 10.0, WIDTH), [
        agent(n, 145.0, 0.0, v=0.0, lanes=(1,)),  # 133.5 m from the ego's box centre at t = 0
        agent(n, 100.0, 0.0, v=10.0, lanes=(1,)),  # 88.5 m, driving away
    ])
    frames = run(build_observation("reactive"), sc)
    assert 1 not in frames[0].ids and 2 in frames[0].ids
    present = np.array([2 in fr.ids for fr in frames])
    gone = int(np.argmin(present))
    assert gone > 0 and not present[gone:].any()
    last_x = state_of(frames[gone - 1], 2)[0]
    assert last_x - (10.0 + PACIFICA.rear_axle_to_center) == pytest.approx(100.0, abs=1.2)


def _merge_scene(behavior: Behavior, n: int, ego_x: float = 58.0, seed: int = 0,
                 own: Behavior | None = None) -> tuple[Scenario, np.ndarray]:
    """Agent in lane 1 at 10 m/s; the ego beside-ahead in lane 2, heading 0.15 rad towards lane 1.
    ``behavior``: the scenario's letter; ``own``: the agent's own behaviour (default: the letter,
    as our recipes give spawned traffic)."""
    yaw = -0.15
    ego = ego_log(n, ego_x, WIDTH, yaw=yaw, v=10.0)
    car = agent(n, 50.0, 0.0, v=10.0, lanes=(1,), behavior=behavior if own is None else own)
    return make(two_lane_road(), ego, [car], seed=seed, behavior=behavior), ego


def _speeds(name: str, behavior: Behavior, steps: int = 5, **kw) -> np.ndarray:
    sc, ego = _merge_scene(behavior, num_steps(3.0), **kw)
    frames = run(build_observation(name), sc, steps=steps)
    return np.array([np.hypot(*state_of(fr, 1)[3:5]) for fr in frames])


def test_interplan_assertive_keeps_going_cautious_yields_to_a_merging_ego():
    assertive = _speeds("interplan", Behavior.ASSERTIVE)
    cautious = _speeds("interplan", Behavior.CAUTIOUS)
    np.testing.assert_allclose(assertive, 10.0)  # the ego box is not in its lane yet
    assert cautious[-1] < 9.2 and np.all(np.diff(cautious) < 0)  # brakes for ego_expanded
    # nuPlan's agents ignore the footprint; an ego behind the agent is ignored by everyone
    np.testing.assert_allclose(_speeds("reactive", Behavior.CAUTIOUS), 10.0)
    np.testing.assert_allclose(_speeds("interplan", Behavior.CAUTIOUS, ego_x=40.0), 10.0)
    # a scenario without a letter takes interPlan's default, ASSERTIVE (configurable)
    np.testing.assert_allclose(_speeds("interplan", Behavior.DEFAULT), 10.0)
    sc, _ = _merge_scene(Behavior.DEFAULT, num_steps(3.0))
    frames = run(build_observation("interplan", default_behavior="cautious"), sc, steps=5)
    np.testing.assert_allclose([np.hypot(*state_of(fr, 1)[3:5]) for fr in frames], cautious)
    with pytest.raises(ValueError, match="default_behavior"):
        build_observation("interplan", default_behavior="polite")


def _follow_speeds(letter: Behavior, own: Behavior, steps: int = 30) -> np.ndarray:
    """A car in lane 1 at 10 m/s, 30 m behind the ego driving 5 m/s in the same lane."""
    n = num_steps(5.0)
    car = agent(n, 20.0, 0.0, v=10.0, lanes=(1,), behavior=own)
    sc = make(two_lane_road(), ego_log(n, 50.0, 0.0, v=5.0), [car], behavior=letter)
    frames = run(build_observation("interplan"), sc, steps=steps)
    return np.array([np.hypot(*state_of(fr, 1)[3:5]) for fr in frames])


def test_interplan_cautious_mark_treats_the_ego_ahead_as_stopped_only_on_marked_cars():
    # side by side: a car individually marked CAUTIOUS (interPlan's extra_agents_to_spawn) and cars
    # carrying the scenario's letter (interPlan's density traffic, per-agent DEFAULT)
    marked = _follow_speeds(Behavior.ASSERTIVE, Behavior.CAUTIOUS)
    plain = _follow_speeds(Behavior.ASSERTIVE, Behavior.ASSERTIVE)
    letter_only = _follow_speeds(Behavior.CAUTIOUS, Behavior.CAUTIOUS)
    np.testing.assert_allclose(plain, letter_only)  # the letter alone never changes the ego's speed
    assert marked[-1] < plain[-1] - 0.5  # the marked car brakes harder: the ego counts as standing
    # the marked car's deceleration is the IDM of a stopped lead at the same gap
    assert marked[1] == pytest.approx(10.0 - 0.2, abs=1e-9)  # clipped at -2 m/s^2


def test_interplan_mixed_is_deterministic_for_a_seed():
    a = _speeds("interplan", Behavior.MIXED, steps=10, seed=3)
    b = _speeds("interplan", Behavior.MIXED, steps=10, seed=3)
    np.testing.assert_array_equal(a, b)
    cautious = _speeds("interplan", Behavior.CAUTIOUS, steps=10)
    assert cautious[-1] < a[-1] < 10.0  # yields on some coin flips only


def test_stopped_vehicles_never_move_and_block_traffic():
    n = num_steps(20.0)
    parked = agent(n, 120.0, 0.4, yaw=0.1, v=0.0, behavior=Behavior.STOPPED)
    parked["states"][:, 3] = 3.0  # even a logged speed does not make it move
    sc = make(two_lane_road(), ego_log(n, 20.0, WIDTH), [parked, agent(n, 60.0, 0.0, v=8.0, lanes=(1,))],
              behavior=Behavior.ASSERTIVE)
    for name in ("reactive", "interplan"):
        frames = run(build_observation(name), sc)
        for fr in frames:
            np.testing.assert_array_equal(state_of(fr, 1), [120.0, 0.4, 0.1, 0.0, 0.0])
        follower = np.array([state_of(fr, 2) for fr in frames])
        boxes = box_corners(follower[:, 0], follower[:, 1], follower[:, 2], 4.8, 2.0)
        assert not boxes_overlap(boxes, box_corners(120.0, 0.4, 0.1, 4.8, 2.0)).any()
        assert np.hypot(*follower[-1, 3:5]) < 0.05


def test_triggered_pedestrian_waits_for_the_ego_then_crosses():
    n = num_steps(20.0)
    never = np.zeros(n, bool)  # what the log shows does not matter in closed loop
    ped = agent(n, 120.0, -3.0, kind=AgentType.PEDESTRIAN, size=(0.8, 0.9, 1.8), valid=never, trigger=50.0,
                ped_path=(120.0, -3.0, 120.0, 6.0), cross_time=9.0)
    sc = make(two_lane_road(), ego_log(n, 0.0, v=8.0), [ped])
    ego_x = sc.ego[HISTORY_STEPS:, StateIdx.X]
    k0 = int(np.argmax(120.0 - ego_x < 50.0)) + 1  # the ego is within 50 m at k0 - 1
    frames = run(build_observation("interplan"), sc)
    present = np.array([1 in fr.ids for fr in frames])
    assert not present[:k0].any() and present[k0:].all()
    steps = int(round(9.0 / DT))
    # interPlan reports its scripted pedestrians standing (velocity 0) while they walk
    np.testing.assert_allclose(state_of(frames[k0], 1), [120.0, -3.0, np.pi / 2, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(state_of(frames[k0 + steps // 2], 1)[:2], [120.0, 1.5], atol=1e-9)
    np.testing.assert_allclose(state_of(frames[k0 + steps], 1), [120.0, 6.0, np.pi / 2, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(state_of(frames[-1], 1)[:2], [120.0, 6.0])
    # optionally visible while waiting, standing at its start
    frames = run(build_observation("reactive", show_waiting_pedestrians=True), sc)
    np.testing.assert_allclose(state_of(frames[0], 1), [120.0, -3.0, np.pi / 2, 0.0, 0.0], atol=1e-9)


def _idm_overlaps(sc: Scenario, name: str) -> list[str]:
    """Steps where an IDM agent's box overlaps another vehicle (IDM agent or parked), the ego
    replaying its expert log."""
    obs = build_observation(name)
    frames = run(obs, sc)
    idm_ids = set(obs._ids.tolist())
    problems = []
    for k, fr in enumerate(frames):
        veh = fr.types == AgentType.VEHICLE
        c = box_corners(fr.states[veh, 0], fr.states[veh, 1], fr.states[veh, 2], fr.size[veh, 0], fr.size[veh, 1])
        ov = boxes_overlap(c[:, None], c[None])
        np.fill_diagonal(ov, False)
        is_idm = np.isin(fr.ids[veh], list(idm_ids))
        # nuPlan's IDM agents have no right-of-way logic: two of them crossing inside a junction
        # may touch (a known limitation, docs/fidelity.md); anywhere else an overlap is a bug
        centre = fr.states[veh, :2]
        in_junction = np.zeros(len(centre), bool)
        for poly in sc.map.intersections.values():
            in_junction |= shapely.contains_xy(poly, centre[:, 0], centre[:, 1])
        for a, b in np.argwhere(ov & is_idm[:, None]):
            if in_junction[a] or in_junction[b]:
                continue
            problems.append(f"{sc.id} t={k * DT:.1f}s: agent {fr.ids[veh][a]} overlaps {fr.ids[veh][b]}")
    return problems


def test_reactive_agents_do_not_collide_in_generated_scenarios(small_val14):
    problems, moved = [], 0
    for sc in small_val14:
        problems += _idm_overlaps(sc, "reactive")
        moved += int(sc.agents.valid[:, HISTORY_STEPS].sum())
    assert problems == []
    assert moved > 100


def test_interplan_world_reproduces_the_jaywalkers_of_the_log(small_interplan):
    by_type = {sc.type: sc for sc in small_interplan}
    sc = by_type["jaywalker"]
    frames = run(build_observation("interplan"), sc)
    ag = sc.agents
    scripted = np.flatnonzero(np.isfinite(ag.trigger_distance))
    assert len(scripted)
    for k, fr in enumerate(frames):
        for r in scripted:
            st = state_of(fr, int(ag.ids[r]))
            assert (st is not None) == bool(ag.valid[r, HISTORY_STEPS + k]), (k, r)
            if st is not None:  # where the log has it, reported standing
                np.testing.assert_allclose(st[:3], ag.states[r, HISTORY_STEPS + k, :3], atol=1e-6)
                np.testing.assert_array_equal(st[3:], [0.0, 0.0])
    for t in ("low_traffic_density", "high_traffic_density", "overtake"):
        assert _idm_overlaps(by_type[t], "interplan") == []


def test_ego_box_uses_the_rear_axle():
    state = np.zeros(EGO_STATE_DIM)
    state[StateIdx.YAW] = np.pi / 2
    box = ego_box(state)
    np.testing.assert_allclose(box.mean(0), [0.0, PACIFICA.rear_axle_to_center], atol=1e-12)
