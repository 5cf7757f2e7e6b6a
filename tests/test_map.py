import numpy as np
import pytest

from sah_cli.geometry import project_points, wrap_angle
from sah_cli.map.towns import build_town
from sah_cli.types import TOWNS, LightState, SahError, TurnKind


@pytest.fixture(scope="module", params=TOWNS)
def town(request):
    return request.param, build_town(request.param, 0)


def test_town_is_deterministic(town):
    name, m = town
    again = build_town(name, 0)
    assert sorted(m.lanes) == sorted(again.lanes)
    assert all(np.array_equal(m.lanes[k].centerline, again.lanes[k].centerline) for k in m.lanes)
    other = build_town(name, 1)
    assert m.bounds() != other.bounds()


def test_lane_topology(town):
    _, m = town
    for lane in m.lanes.values():
        for succ in lane.successors:
            # successive lanes join end to start
            assert np.linalg.norm(lane.centerline[-1] - m.lanes[succ].centerline[0]) < 0.05
            assert lane.id in m.lanes[succ].predecessors
        if lane.left is not None:
            assert m.lanes[lane.left].right == lane.id
            assert m.lanes[lane.left].roadblock == lane.roadblock
    dead = [ln for ln in m.lanes.values() if not ln.successors]
    # only a few lane drops at bends where a wider street meets a narrower one
    assert len(dead) <= 4
    spacing = np.linalg.norm(np.diff(m.lanes[next(iter(m.lanes))].centerline, axis=0), axis=1)
    assert spacing.max() < 1.01


def test_junctions_have_lights_and_turns(town):
    name, m = town
    turns = {ln.turn for ln in m.lanes.values() if ln.is_connector}
    assert {TurnKind.LEFT, TurnKind.RIGHT, TurnKind.STRAIGHT} <= turns
    assert len(m.light_programs) >= 4
    prog = next(iter(m.light_programs.values()))
    t = np.arange(0, prog.cycle_s, 0.1)
    states = prog.states(t)
    for st in states.values():
        assert (st == LightState.GREEN).any() and (st == LightState.RED).any() and (st == LightState.YELLOW).any()
    # opposing approaches share a phase: at most two groups of a junction green at once, and
    # then they arrive from opposite directions
    greens = np.stack([st == LightState.GREEN for st in states.values()])
    assert greens.sum(0).max() <= 2
    heading = {ln.light_group: float(ln.headings[0]) for ln in m.lanes.values()
               if ln.is_connector and ln.light_group is not None}
    shared = [ph for p in m.light_programs.values() for ph in p.phases if len(ph) == 2]
    assert shared, "some junction has opposing approaches"
    for a, b in shared:
        assert abs(wrap_angle(heading[a] - heading[b] - np.pi)) < np.radians(35)
    assert all(len(ph) <= 2 for p in m.light_programs.values() for ph in p.phases)


def test_driving_side(town):
    name, m = town
    lane = next(ln for ln in m.lanes.values() if ln.oncoming is not None and not ln.is_connector)
    onc = m.lanes[lane.oncoming]
    _, lat = project_points(lane.centerline, lane.s, onc.centerline[len(onc.centerline) // 2][None])
    # right-hand traffic has the oncoming lane on the left (positive lateral); Singapore the opposite
    assert (lat[0] < 0) == (name == "singapore")
    assert m.left_hand == (name == "singapore")


def test_queries_and_routes(town):
    _, m = town
    lane = next(ln for ln in m.lanes.values() if not ln.is_connector and ln.length > 50)
    p = lane.centerline[len(lane.centerline) // 2]
    assert m.lane_at(p, float(lane.headings[len(lane.centerline) // 2])) == lane.id
    assert m.in_drivable_area(p[None])[0]
    xmax, ymax = m.bounds()[2:]
    assert m.distance_to_drivable(np.array([[xmax + 200.0, ymax + 200.0]]))[0] > 150
    # a route two junctions away exists and follows successors
    target = lane.successors[0]
    target = m.lanes[target].successors[0]
    route = m.route_lanes(lane.id, target)
    assert route[0] == lane.id and route[-1] == target
    assert all(b in m.lanes[a].successors for a, b in zip(route, route[1:]))


def test_speed_limits_and_styles():
    lv, bos = build_town("las_vegas", 0), build_town("boston", 0)
    lv_lanes = [ln for ln in lv.lanes.values() if not ln.is_connector]
    assert min(ln.speed_limit for ln in lv_lanes) >= 15.0 and max(ln.speed_limit for ln in lv_lanes) <= 20.0
    assert max(len(rb.lanes) for rb in lv.roadblocks.values() if not rb.is_connector) >= 3
    assert lv.carparks, "Las Vegas has pick-up/drop-off bays"
    assert all(11.0 <= ln.speed_limit <= 13.0 for ln in bos.lanes.values() if not ln.is_connector)
    pit = build_town("pittsburgh", 0)
    heading_change = max(abs(np.ptp(np.unwrap(ln.headings))) for ln in pit.lanes.values() if not ln.is_connector)
    assert heading_change > 0.5, "Pittsburgh roads bend"
    assert abs(wrap_angle(0.0)) == 0.0


def test_unknown_town():
    with pytest.raises(SahError, match="valid towns"):
        build_town("paris", 0)
