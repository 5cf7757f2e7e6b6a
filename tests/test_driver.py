"""The expert driver on a hand-built straight road: following, stopping, lights, lane changes."""

from __future__ import annotations

import numpy as np

from sah_cli.geometry import box_corners, boxes_overlap
from sah_cli.map.model import Lane, LightProgram, RoadMap, Roadblock
from sah_cli.scenario.actors import PACIFICA, DriverParams, StaticSpec, VehicleSpec
from sah_cli.scenario.driver import simulate
from sah_cli.scenario.longitudinal import idm_accel
from sah_cli.types import AgentType, LightState, StateIdx, TurnKind


def road(n_lanes: int = 2, length: float = 400.0, with_light: bool = False, light_offset_s: float = 0.0) -> RoadMap:
    """Straight eastbound road with ``n_lanes`` lanes (lane 1 leftmost), optional signalised connector
    (group 7: green for 10 s from cycle time 0, 3 s yellow, then red; 50 s cycle)."""
    lanes, w = {}, 3.5
    xs = np.arange(0.0, length + 0.25, 0.5)
    ids = list(range(1, n_lanes + 1))
    for k, lid in enumerate(ids):
        y = -k * w
        c = np.column_stack([xs, np.full_like(xs, y)])
        lanes[lid] = dict(id=lid, centerline=c, left_boundary=c + [0, w / 2], right_boundary=c - [0, w / 2],
                          width=w, speed_limit=12.0, roadblock=100,
                          left=ids[k - 1] if k > 0 else None, right=ids[k + 1] if k + 1 < n_lanes else None)
    rbs = {100: Roadblock(100, tuple(ids))}
    programs = {}
    if with_light:
        xs2 = np.arange(length, length + 30.25, 0.5)
        c = np.column_stack([xs2, np.zeros_like(xs2)])
        lanes[50] = dict(id=50, centerline=c, left_boundary=c + [0, w / 2], right_boundary=c - [0, w / 2], width=w,
                         speed_limit=12.0, roadblock=200, predecessors=(1,), is_connector=True,
                         turn=TurnKind.STRAIGHT, light_group=7, intersection=1)
        lanes[1]["successors"] = (50,)
        rbs[200] = Roadblock(200, (50,), is_connector=True, intersection=1)
        programs = {1: LightProgram(1, ((7,), (8,)), (10.0, 30.0), offset_s=light_offset_s)}
    return RoadMap("test", {k: Lane(**v) for k, v in lanes.items()}, rbs, light_programs=programs)


def ego(**kw) -> VehicleSpec:
    kw.setdefault("params", DriverParams(speed_factor=1.0))
    return VehicleSpec(is_ego=True, length=PACIFICA["length"], width=PACIFICA["width"], **kw)


def test_idm_accel_limits():
    p = {"s0": 2.0, "T": 1.5, "a": 1.0, "b": 2.0}
    assert abs(idm_accel(np.array(0.0), np.array(10.0), np.array(1e9), np.array(0.0), p) - 1.0) < 1e-9
    assert abs(idm_accel(np.array(10.0), np.array(10.0), np.array(1e9), np.array(0.0), p)) < 1e-9
    assert idm_accel(np.array(10.0), np.array(10.0), np.array(5.0), np.array(0.0), p) < -5.0


def test_follows_and_stops_behind_a_stopped_car():
    m = road(1)
    cars = [ego(route=[100], lane=1, s=5.0, speed=10.0),
            VehicleSpec(route=[100], lane=1, s=60.0, speed=8.0, params=DriverParams(speed_factor=0.7),
                        lane_changes=False)]
    st = [StaticSpec(200.0, 0.0, 0.0, 4.5, 2.0, 1.5, AgentType.VEHICLE)]
    log = simulate(m, cars, st, [], 400, np.zeros((400, 0), np.uint8), np.random.default_rng(0))
    e = log.ego
    assert e[-1, StateIdx.VX] < 0.1 and e[-1, StateIdx.X] < 190.0
    lead = log.vehicles[0]
    e_box = box_corners(e[:, 0] + 1.461 * np.cos(e[:, 2]), e[:, 1], e[:, 2], 5.176, 2.297)
    l_box = box_corners(lead[:, 0], lead[:, 1], lead[:, 2], 4.8, 2.0)
    assert not boxes_overlap(e_box, l_box).any()
    # physically consistent: speed integrates to the travelled distance
    assert abs((e[-1, 0] - e[0, 0]) - np.sum(0.5 * (e[1:, 3] + e[:-1, 3]) * 0.1)) < 1.0


def test_stops_at_red_and_goes_at_green():
    # the cycle starts 35 s in: red for the ego's group until t = 15 s, then green. Driving on at
    # 10 m/s the ego would reach the stop line (lane end, x = 120) at ~9.6 s, during the red.
    m = road(1, length=120.0, with_light=True, light_offset_s=35.0)
    n = 200
    lights = m.light_states(np.arange(n) * 0.1)
    log = simulate(m, [ego(route=[100, 200], lane=1, s=20.0, speed=10.0)], [], [], n, lights,
                   np.random.default_rng(0))
    front = log.ego[:, StateIdx.X] + 4.049  # rear axle -> front bumper
    v = log.ego[:, StateIdx.VX]
    green_on = int(np.argmax(lights[:, 0] == LightState.GREEN))
    assert green_on == 150 and (lights[:green_on, 0] == LightState.RED).all()
    # it stops at the red: never past the stop line, standing still just before it when green comes
    assert front[:green_on].max() <= 120.0
    assert v[green_on - 10:green_on].max() < 0.2 and front[green_on] > 112.0
    # and goes at the green: across the line within 4 s, then on through the junction
    entered = int(np.argmax(front > 120.0))
    assert green_on < entered < green_on + 40
    assert lights[entered - 1, 0] != LightState.RED
    assert front[-1] > 130.0 and v[-1] > 5.0


def test_mandatory_lane_change_is_smooth():
    m = road(2)
    # the route only continues from lane 1: make lane 2 end early by asking for lane 1 as the target
    spec = ego(route=[100], lane=2, s=5.0, speed=10.0, target_lanes=(1,))
    log = simulate(m, [spec], [], [], 200, np.zeros((200, 0), np.uint8), np.random.default_rng(0))
    y = log.ego[:, StateIdx.Y]
    assert abs(y[0] + 3.5) < 0.05 and abs(y[-1]) < 0.1
    lateral_speed = np.abs(np.diff(y)) / 0.1
    assert lateral_speed.max() < 2.0, "a 3-5 s manoeuvre, not a jump"
    assert 1 in log.ego_lanes and 2 in log.ego_lanes


def junction(oncoming: bool = True) -> RoadMap:
    """An eastbound approach (lane 1) with a permissive left turn (connector 50) north into lane 3,
    and the westbound oncoming road (lane 2, straight connector 60, lane 4); one shared green."""
    w = 3.5
    xs = np.arange(0.0, 100.25, 0.5)
    c1 = np.column_stack([xs, np.full_like(xs, -1.75)])
    a = np.linspace(-np.pi / 2, 0.0, 60)
    c50 = np.column_stack([100.0 + 13.75 * np.cos(a), 12.0 + 13.75 * np.sin(a)])
    ys = np.arange(12.0, 200.25, 0.5)
    c3 = np.column_stack([np.full_like(ys, 113.75), ys])
    xw = np.arange(300.0, 119.75, -0.5)
    c2 = np.column_stack([xw, np.full_like(xw, 1.75)])
    xc = np.arange(120.0, 94.75, -0.5)
    c60 = np.column_stack([xc, np.full_like(xc, 1.75)])
    xo = np.arange(95.0, -0.25, -0.5)
    c4 = np.column_stack([xo, np.full_like(xo, 1.75)])

    def lane(lid, c, rb, **kw):
        from sah_cli.geometry import offset_polyline
        return Lane(id=lid, centerline=c, left_boundary=offset_polyline(c, w / 2),
                    right_boundary=offset_polyline(c, -w / 2), width=w, speed_limit=12.0, roadblock=rb, **kw)

    lanes = {1: lane(1, c1, 101, successors=(50,)),
             50: lane(50, c50, 150, predecessors=(1,), successors=(3,), is_connector=True, turn=TurnKind.LEFT,
                      light_group=7, intersection=1),
             3: lane(3, c3, 103, predecessors=(50,)),
             2: lane(2, c2, 102, successors=(60,)),
             60: lane(60, c60, 160, predecessors=(2,), successors=(4,), is_connector=True,
                      turn=TurnKind.STRAIGHT, light_group=8, intersection=1),
             4: lane(4, c4, 104, predecessors=(60,))}
    rbs = {101: Roadblock(101, (1,)), 150: Roadblock(150, (50,), is_connector=True, intersection=1),
           103: Roadblock(103, (3,)), 102: Roadblock(102, (2,)),
           160: Roadblock(160, (60,), is_connector=True, intersection=1), 104: Roadblock(104, (4,))}
    programs = {1: LightProgram(1, ((7, 8),), (200.0,))}
    return RoadMap("junction", lanes, rbs, light_programs=programs)


def test_permissive_left_turn_gives_way_to_oncoming_traffic():
    m = junction()
    t = np.arange(150) * 0.1
    lights = m.light_states(t)
    assert (lights == LightState.GREEN).all()  # both approaches share the green
    me = ego(route=[101, 150, 103], lane=1, s=100.0 - 4.049 - 1.0, speed=0.0)
    alone = simulate(m, [me], [], [], 150, lights, np.random.default_rng(0))
    car = VehicleSpec(route=[102, 160, 104], lane=2, s=180.0 - 40.0, speed=12.0,
                      params=DriverParams(speed_factor=1.0), lane_changes=False)
    log = simulate(m, [me, car], [], [], 150, lights, np.random.default_rng(0))

    def entry_step(lg) -> int:
        on = np.asarray(lg.ego_lane_per_step) == 50
        assert on.any(), "the ego turns"
        return int(np.argmax(on))

    e_alone, e_wait = entry_step(alone), entry_step(log)
    onc = log.vehicles[0]
    passed = int(np.argmax(onc[:, StateIdx.X] < 100.0))  # the oncoming car is through the conflict
    assert e_alone < 40  # with nobody coming it pulls away at once (3 s from standstill to the connector)
    assert e_alone < passed < e_wait < passed + 50  # it waited for the oncoming car, then went
    e = log.ego
    e_box = box_corners(e[:, 0] + 1.461 * np.cos(e[:, 2]), e[:, 1] + 1.461 * np.sin(e[:, 2]), e[:, 2], 5.176, 2.297)
    o_box = box_corners(onc[:, 0], onc[:, 1], onc[:, 2], 4.8, 2.0)
    assert not boxes_overlap(e_box, o_box).any()


def _kerb_car(edge: float, nudge: bool, x: float = 150.0, width: float = 1.9) -> StaticSpec:
    """A car parked against the right kerb of lane 1 with its inner edge ``edge`` m from the centreline."""
    return StaticSpec(x, -(edge + width / 2), 0.0, 4.6, width, 1.5, AgentType.VEHICLE, nudge=nudge)


def test_vehicles_nudge_past_a_kerbside_car_inside_their_lane():
    import shapely

    m = road(1)
    cars = [ego(route=[100], lane=1, s=5.0, speed=10.0),
            VehicleSpec(route=[100], lane=1, s=40.0, speed=10.0, params=DriverParams(speed_factor=1.0),
                        lane_changes=False)]
    st = _kerb_car(0.9, nudge=True)
    log = simulate(m, cars, [st], [], 260, np.zeros((260, 0), np.uint8), np.random.default_rng(0))
    e = log.ego
    parked = shapely.Polygon(box_corners(st.x, st.y, st.yaw, st.length, st.width))
    e_box = box_corners(e[:, 0] + 1.461 * np.cos(e[:, 2]), e[:, 1] + 1.461 * np.sin(e[:, 2]), e[:, 2], 5.176, 2.297)
    clearance = min(parked.distance(shapely.Polygon(b)) for b in e_box)
    assert e[-1, 0] > 200.0 and e[:, StateIdx.VX].min() > 8.0, "passes without stopping"
    assert clearance > 0.2
    # the shift is the clearance the ego needs (1.149 + 0.4 - 0.9 m), taken smoothly and given back
    assert 0.5 < e[:, StateIdx.Y].max() < 0.75 and abs(e[-1, StateIdx.Y]) < 0.05
    lat_acc = np.diff(e[:, StateIdx.Y], 2) / 0.01
    assert np.abs(lat_acc).max() < 1.5
    other = log.vehicles[0]
    o_box = box_corners(other[:, 0], other[:, 1], other[:, 2], 4.8, 2.0)
    assert other[-1, 0] > 200.0 and min(parked.distance(shapely.Polygon(b)) for b in o_box) > 0.2
    assert 0.3 < other[:, 1].max() < 0.6, "a 2 m car needs less room (1.0 + 0.4 - 0.9 m)"


def test_kerbside_car_blocks_when_not_nudgeable_or_too_far_in():
    m = road(1)
    for st in (_kerb_car(0.9, nudge=False), _kerb_car(0.5, nudge=True)):
        log = simulate(m, [ego(route=[100], lane=1, s=5.0, speed=10.0)], [st], [], 260,
                       np.zeros((260, 0), np.uint8), np.random.default_rng(0))
        e = log.ego
        assert e[-1, StateIdx.VX] < 0.1 and e[-1, 0] + 4.049 < st.x - st.length / 2
        assert np.abs(e[:, StateIdx.Y]).max() < 0.05, "no nudge"


def test_a_scripted_cut_in_waits_for_its_gap_and_then_changes_in_front_of_the_ego():
    from sah_cli.scenario.actors import CutIn

    m = road(2)
    # the ego in lane 2 (right); the cutter in lane 1 beside it, 2 m/s faster, cuts in from t = 1 s
    # once it is 4 m clear of the ego's bumper, and then slows to 0.4 x the limit
    cut = CutIn(time=1.0, lane=2, min_gap=4.0, duration=2.5, speed_factor=0.4, deadline=8.0)
    cars = [ego(route=[100], lane=2, s=5.0, speed=8.0, params=DriverParams(speed_factor=8.0 / 12.0)),
            VehicleSpec(route=[100], lane=1, s=11.0, speed=10.0, params=DriverParams(speed_factor=10.0 / 12.0),
                        lane_changes=False, cut_in=cut)]
    log = simulate(m, cars, [], [], 150, np.zeros((150, 0), np.uint8), np.random.default_rng(0))
    e, c = log.ego, log.vehicles[0]
    assert log.vehicle_lanes[0] == (1, 2), "it ends in the ego's lane"
    assert abs(c[-1, 1] + 3.5) < 0.1 and abs(c[5, 1]) < 0.05
    # it starts moving over only once its rear bumper is 4 m ahead of the ego's front bumper
    start = int(np.argmax(c[:, 1] < -0.05))
    rear = c[start, 0] - 0.5 * 4.8
    assert start >= 10 and rear - (e[start, 0] + 4.049) >= 3.5
    # then it slows (0.4 x 12 m/s) and the ego, braking behind it, never touches it
    assert abs(np.hypot(c[-1, 3], c[-1, 4]) - 4.8) < 0.3 and e[-1, StateIdx.VX] < 5.5
    e_box = box_corners(e[:, 0] + 1.461 * np.cos(e[:, 2]), e[:, 1] + 1.461 * np.sin(e[:, 2]), e[:, 2], 5.176, 2.297)
    c_box = box_corners(c[:, 0], c[:, 1], c[:, 2], 4.8, 2.0)
    assert not boxes_overlap(e_box, c_box).any()


def test_a_cut_in_past_its_deadline_does_not_happen():
    from sah_cli.scenario.actors import CutIn

    m = road(2)
    # the cutter is never 30 m clear of the ego before the deadline: it stays in its lane
    cut = CutIn(time=1.0, lane=2, min_gap=30.0, duration=2.5, deadline=4.0)
    cars = [ego(route=[100], lane=2, s=5.0, speed=8.0),
            VehicleSpec(route=[100], lane=1, s=11.0, speed=9.0, params=DriverParams(speed_factor=9.0 / 12.0),
                        lane_changes=False, cut_in=cut)]
    log = simulate(m, cars, [], [], 150, np.zeros((150, 0), np.uint8), np.random.default_rng(0))
    assert log.vehicle_lanes[0] == (1,) and np.abs(log.vehicles[0][:, 1]).max() < 0.05


def _merge_run(courteous: bool, seeks: bool, stream: list[tuple[float, float]], ego_speed: float = 8.0,
               n: int = 150, ego_factor: float = 1.0):
    """The ego in lane 2 that must change into lane 1 (its target lane), beside a stream of cars in
    lane 1 at (start arc length, speed); no lane changes of their own."""
    m = road(2)
    cars = [ego(route=[100], lane=2, s=50.0, speed=ego_speed, target_lanes=(1,), seeks_gap=seeks,
                params=DriverParams(speed_factor=ego_factor))]
    for s, v in stream:
        cars.append(VehicleSpec(route=[100], lane=1, s=s, speed=v, params=DriverParams(speed_factor=v / 12.0),
                                lane_changes=False, yields_to_merge=courteous))
    return simulate(m, cars, [], [], n, np.zeros((n, 0), np.uint8), np.random.default_rng(0))


def _no_contact(log) -> bool:
    e = log.ego
    e_box = box_corners(e[:, 0] + 1.461 * np.cos(e[:, 2]), e[:, 1] + 1.461 * np.sin(e[:, 2]), e[:, 2], 5.176, 2.297)
    for k in range(log.vehicles.shape[0]):
        c = log.vehicles[k]
        if boxes_overlap(e_box, box_corners(c[:, 0], c[:, 1], c[:, 2], 4.8, 2.0)).any():
            return False
    return True


def test_a_courteous_driver_opens_a_gap_for_the_waiting_ego_and_a_plain_one_does_not():
    # a car 4 m behind the ego's rear bumper in the target lane, both wanting 8 m/s: too close for
    # the merge (it would have to brake harder than 3 m/s^2). Side by side: a courteous and a plain driver.
    follower_s = 50.0 - 1.05 - 4.0 - 0.5 * 4.8 - 0.6  # its rear axle (REAR_FRAC) ~ 4 m behind the ego
    runs = {c: _merge_run(c, seeks=False, stream=[(follower_s, 8.0)], n=120, ego_factor=8.0 / 12.0)
            for c in (True, False)}
    v_c, v_p = (np.hypot(runs[c].vehicles[0][:, 3], runs[c].vehicles[0][:, 4]) for c in (True, False))
    # nobody reacts during the 2 s of history; then the courteous one slows and the ego gets in
    assert abs(v_c[19] - 8.0) < 0.05 and v_c[30] < 7.5
    assert runs[True].ego_lanes == (2, 1) and _no_contact(runs[True])
    # the plain one keeps its speed, and the ego, as fast as it, never finds the gap
    assert np.abs(v_p - 8.0).max() < 0.05
    assert runs[False].ego_lanes == (2,) and np.abs(runs[False].ego[:, StateIdx.Y] + 3.5).max() < 0.05


def test_a_gap_seeking_ego_slows_to_the_slow_lane_and_merges_into_a_gap():
    # a queue of courteous drivers in the target lane at 4 m/s, a car every 20 m (15 m bumper to
    # bumper); the ego at 10 m/s beside it
    stream = [(s, 4.0) for s in np.arange(20.0, 200.0, 20.0)]
    log = _merge_run(courteous=True, seeks=True, stream=stream, ego_speed=10.0, n=300)
    e = log.ego
    assert log.ego_lanes == (2, 1) and abs(e[-1, StateIdx.Y]) < 0.2 and _no_contact(log)
    start = int(np.argmax(log.ego_lane_per_step == 1))  # the step its lane change starts
    # it slowed gently (seeking: at most 2 m/s^2, its jerk at most 3 m/s^3) to about the queue's speed first,
    # and rolled into the gap (SEEK_MIN_LC_SPEED), not sideways from standstill
    assert 20 < start and 1.9 <= e[start, StateIdx.VX] < 4.0
    assert e[20:start, StateIdx.AX].min() > -2.05
    assert np.abs(np.diff(e[20:start, StateIdx.AX])).max() / 0.1 < 3.05  # SEEK_JERK
    # without seeking it would not have slowed for the queue before the merge
    plain = _merge_run(courteous=True, seeks=False, stream=stream, ego_speed=10.0, n=300)
    assert plain.ego[20:start, StateIdx.VX].min() > e[start, StateIdx.VX] + 2.0
