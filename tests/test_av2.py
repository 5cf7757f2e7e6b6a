"""The Argoverse 2 adapter on the shipped sample log: map, ego, agents, route, errors, render."""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from sah_cli.scenario.splits import default_av2_root

from sah_cli.map.av2 import (
    AV2_CITY_SPEED_LIMITS,
    find_map_file,
    lane_geometry,
    load_av2_map,
    map_speed_limit,
    resolve_speed_limit,
    turn_kind,
)
from sah_cli.scenario.av2 import (
    ANNOTATIONS,
    ANNOTATIONS_WITH_EGO,
    EGO_POSES,
    LaneMatcher,
    load_av2_log,
    load_av2_split,
    local_poly_fit,
    route_roadblocks,
)
from sah_cli.geometry import polyline_headings, resample_polyline
from sah_cli.scenario.birdseye import render_scenario
from sah_cli.scenario.scenario import HISTORY_STEPS
from sah_cli.types import AgentType, Behavior, LaneType, SahError, StateIdx, TurnKind

DATA = default_av2_root()  # the sample shipped in the package (sah_cli/data/argoverse2)
SAMPLE = DATA / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"



@pytest.fixture(scope="module")
def sample():
    return load_av2_log(SAMPLE)


def _copy_log(dst: Path) -> Path:
    """A writable copy of the sample log (with the data NOTICE next to it, as its licence asks)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    if not (dst.parent / "NOTICE").exists():
        shutil.copyfile(DATA / "NOTICE", dst.parent / "NOTICE")
    shutil.copytree(SAMPLE, dst)
    for p in dst.rglob("*"):
        p.chmod(0o755 if p.is_dir() else 0o644)  # the shared data is read-only
    dst.chmod(0o755)
    return dst


# ---------------------------------------------------------------------------- map
def test_map_lanes_widths_and_topology(sample):
    m = sample.map
    assert len(m.lanes) == 199
    assert m.name == "av2/PIT/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
    vehicle = [ln for ln in m.lanes.values() if ln.lane_type != LaneType.BIKE]
    assert {ln.lane_type for ln in m.lanes.values()} == {LaneType.VEHICLE, LaneType.BUS, LaneType.BIKE}
    widths = np.array([ln.width for ln in vehicle if not ln.is_connector])
    assert 3.0 <= np.median(widths) <= 4.0
    # real streets have some single lanes with a parking strip (6-7 m); most lanes are 2.5-5 m
    assert np.mean((widths >= 2.5) & (widths <= 5.0)) >= 0.85
    assert widths.min() > 2.0 and widths.max() < 10.0
    for ln in m.lanes.values():
        spacing = np.linalg.norm(np.diff(ln.centerline, axis=0), axis=1)
        assert spacing.max() <= 1.0 + 1e-9
        for s in ln.successors:
            assert ln.id in m.lanes[s].predecessors
        for p in ln.predecessors:
            assert ln.id in m.lanes[p].successors
        for side in ("left", "right"):
            nb = getattr(ln, side)
            if nb is not None:  # same direction, same roadblock
                h = np.interp(0.5 * m.lanes[nb].length, m.lanes[nb].s, np.unwrap(m.lanes[nb].headings))
                h0 = np.interp(0.5 * ln.length, ln.s, np.unwrap(ln.headings))
                assert abs((h - h0 + np.pi) % (2 * np.pi) - np.pi) < np.pi / 2
                assert m.lanes[nb].roadblock == ln.roadblock
        assert ln.is_connector == (ln.intersection is not None)
        assert (ln.turn == TurnKind.NONE) == (not ln.is_connector)
        assert ln.speed_limit == pytest.approx(AV2_CITY_SPEED_LIMITS["PIT"])
    assert map_speed_limit(m) == pytest.approx(25 * 0.44704)
    # roadblocks: ordered left to right along neighbour links
    for rb in m.roadblocks.values():
        order = {lid: k for k, lid in enumerate(rb.lanes)}
        for lid in rb.lanes:
            assert m.lanes[lid].roadblock == rb.id
            assert all(m.lanes[x].is_connector == rb.is_connector for x in rb.lanes)
            if m.lanes[lid].right is not None:
                assert order[lid] < order[m.lanes[lid].right]
    assert sum(len(rb.lanes) >= 2 for rb in m.roadblocks.values()) >= 20
    assert len(m.crosswalks) == 11 and len(m.extra_drivable) == 8 and len(m.intersections) >= 2
    assert all(10.0 < cw.area < 400.0 for cw in m.crosswalks)


def test_map_dangling_ids_dropped_and_speed_override(tmp_path):
    src = find_map_file(SAMPLE)
    doc = json.loads(src.read_text())
    ids = {int(k) for k in doc["lane_segments"]}
    dangling = sum(1 for s in doc["lane_segments"].values() for x in s["successors"] if x not in ids)
    assert dangling > 0  # the crop leaves successors pointing outside
    m = load_av2_map(src, default_speed_limit=9.5)
    assert map_speed_limit(m) == 9.5
    assert all(s in m.lanes for ln in m.lanes.values() for s in (*ln.successors, *ln.predecessors))
    assert resolve_speed_limit("PIT", {"PIT": 12.0}) == 12.0
    assert resolve_speed_limit("WDC", {"PIT": 12.0}) == pytest.approx(AV2_CITY_SPEED_LIMITS["WDC"])
    with pytest.raises(SahError):
        resolve_speed_limit("PIT", -1.0)


def test_lane_geometry_and_turns():
    left = np.array([[0.0, 1.75], [10.0, 1.75], [20.0, 1.75]])
    right = np.array([[0.0, -1.75], [20.0, -1.75]])
    c, lb, rb, w = lane_geometry(left, right)
    assert w == pytest.approx(3.5)
    assert np.allclose(c[:, 1], 0.0) and c[0, 0] == 0.0 and c[-1, 0] == pytest.approx(20.0)
    assert len(lb) == len(rb)
    arc = np.stack([10 * np.sin(np.linspace(0, np.pi / 2, 30)), 10 - 10 * np.cos(np.linspace(0, np.pi / 2, 30))], -1)
    assert turn_kind(arc) == TurnKind.LEFT
    assert turn_kind(arc * np.array([1.0, -1.0])) == TurnKind.RIGHT
    assert turn_kind(np.array([[0.0, 0.0], [5.0, 0.2], [10.0, 0.0]])) == TurnKind.STRAIGHT


def test_matcher_follows_every_junction_movement(sample):
    """A path along approach lane -> connector -> exit lane matches exactly those lanes (all turns)."""
    m = sample.map
    matcher = LaneMatcher(m)
    tried = set()
    for c in m.lanes.values():
        if not c.is_connector or c.lane_type == LaneType.BIKE:
            continue
        for p in c.predecessors:
            for s in c.successors:
                if m.lanes[p].is_connector or m.lanes[s].is_connector or min(m.lanes[p].length,
                                                                               m.lanes[s].length) < 3.0:
                    continue
                seq = [p, c.id, s]
                xy = resample_polyline(np.concatenate([m.lanes[i].centerline for i in seq]), 0.5)[2:-2]
                got = [int(x) for x, _ in itertools.groupby(matcher.match(xy, polyline_headings(xy)))]
                assert got == seq, (c.turn.name, seq, got)
                rbs = route_roadblocks(m, got)
                assert rbs == tuple(m.lanes[i].roadblock for i in seq)
                tried.add(c.turn)
    assert {TurnKind.LEFT, TurnKind.RIGHT, TurnKind.STRAIGHT} <= tried


# ---------------------------------------------------------------------------- scenario
def test_sample_scenario_shape(sample):
    sc = sample
    assert sc.id == "av2/adcf7d18-0510-35b0-a2fa-b4cea13a6d76" and sc.type == "av2" and sc.town == "pittsburgh"
    assert sc.duration_s == pytest.approx(13.5) and sc.num_steps == 156
    ag = sc.agents
    assert ag.num_agents == 146
    assert int(ag.of_type(AgentType.VEHICLE).sum()) == 54
    assert int(ag.of_type(AgentType.PEDESTRIAN).sum()) == 38
    statics = ag.of_type(AgentType.TRAFFIC_CONE, AgentType.BARRIER, AgentType.CZONE_SIGN, AgentType.GENERIC_OBJECT)
    assert statics.sum() > 0 and (ag.behavior[statics] == Behavior.STOPPED).all()
    assert np.allclose(ag.states[statics][..., 3:][ag.valid[statics]], 0.0)
    assert len(sc.light_groups) == 0 and sc.light_states.shape == (156, 0)
    assert np.allclose(sc.goal, sc.ego[-1, :3])
    assert np.allclose(sc.expert_reference, sc.ego[HISTORY_STEPS:, :3])
    assert sc.meta["speed_limit_mps"] == pytest.approx(25 * 0.44704)
    assert len(sc.meta["track_uuids"]) == 146


def test_ego_on_lanes_and_route(sample):
    sc, m = sample, sample.map
    xy = sc.ego[:, :2]
    in_lane = np.array([bool(m.lanes_containing(p)) for p in xy])
    assert np.mean(m.in_drivable_area(xy) | in_lane) >= 0.95
    assert np.mean(in_lane) >= 0.95
    # the route covers the lanes the ego drives on, in order, along the roadblock graph
    assert len(sc.route) >= 2
    for a, b in zip(sc.route, sc.route[1:]):
        assert m.roadblock_graph.has_edge(a, b)
    for step in range(HISTORY_STEPS, sc.num_steps, 5):
        lane = m.lane_at(xy[step], float(sc.ego[step, StateIdx.YAW]))
        assert lane is not None and m.lanes[lane].roadblock in sc.route
    assert set(sc.goal_lanes) == set(m.roadblocks[sc.route[-1]].lanes)
    final = m.lane_at(sc.goal[:2], float(sc.goal[2]))
    assert final in sc.goal_lanes


def test_ego_kinematics_plausible(sample):
    ego = sample.ego
    v = ego[:, StateIdx.VX]
    assert np.abs(np.diff(v)).max() < 3.0
    assert v.min() > -0.1 and 4.5 < v.max() < 7.0  # stop-and-go, 0 to ~5.5 m/s
    assert np.abs(ego[:, StateIdx.AX]).max() < 4.0
    assert np.abs(ego[:, StateIdx.VY]).max() < 0.3
    # the speeds integrate to the driven distance (the path is ~38 m)
    path = float(np.sum(np.linalg.norm(np.diff(ego[:, :2], axis=0), axis=1)))
    integrated = float(np.sum(0.5 * (v[1:] + v[:-1]) * 0.1))
    assert 35.0 < path < 41.0 and integrated == pytest.approx(path, rel=0.03)
    # headings agree with the direction of motion while moving
    d = np.diff(ego[:, :2], axis=0)
    moving = np.linalg.norm(d, axis=1) > 0.1
    motion = np.arctan2(d[moving, 1], d[moving, 0])
    err = (motion - ego[:-1, StateIdx.YAW][moving] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(err).max() < 0.1


def test_agent_velocities_match_motion(sample):
    ag = sample.agents
    veh = np.flatnonzero(ag.of_type(AgentType.VEHICLE))
    moving = 0
    for k in veh:
        ok = np.flatnonzero(ag.valid[k])
        run = ok[np.concatenate([[True], np.diff(ok) == 1])]
        if len(run) < 20:
            continue
        st = ag.states[k, run]
        disp = np.linalg.norm(st[-1, :2] - st[0, :2])
        if disp < 10.0:
            continue
        moving += 1
        mean_v = np.hypot(st[:, 3], st[:, 4]).mean()
        assert mean_v * (len(run) - 1) * 0.1 == pytest.approx(
            np.sum(np.linalg.norm(np.diff(st[:, :2], axis=0), axis=1)), rel=0.1)
    assert moving >= 5
    speed = np.hypot(ag.states[..., 3], ag.states[..., 4])[ag.valid]
    assert speed.max() < 20.0
    # moving vehicles on the map follow lanes; parked ones are STOPPED
    lanes = [ag.lanes[k] for k in veh]
    assert sum(1 for ln in lanes if ln) >= 20
    assert (ag.behavior[veh] == Behavior.STOPPED).sum() >= 5


def test_annotations_with_ego_fixture(tmp_path, sample):
    log = _copy_log(tmp_path / SAMPLE.name)
    ann = pd.read_feather(log / ANNOTATIONS)
    stamps = np.sort(ann["timestamp_ns"].unique())
    ego_rows = pd.DataFrame({
        "timestamp_ns": stamps, "track_uuid": "ego-track", "category": "EGO_VEHICLE",
        "length_m": 4.877, "width_m": 2.0, "height_m": 1.5, "qw": 1.0, "qx": 0.0, "qy": 0.0, "qz": 0.0,
        "tx_m": 0.0, "ty_m": 0.0, "tz_m": 0.0, "num_interior_pts": 0,
    })
    with_ego = pd.concat([ann, ego_rows[ann.columns]], ignore_index=True).sort_values("timestamp_ns", kind="stable")
    with_ego.reset_index(drop=True).to_feather(log / ANNOTATIONS_WITH_EGO)
    (log / ANNOTATIONS).unlink()
    sc = load_av2_log(log)
    assert sc.meta["annotations_file"] == ANNOTATIONS_WITH_EGO
    assert sc.agents.num_agents == sample.agents.num_agents
    assert sc.meta["track_uuids"] == sample.meta["track_uuids"]
    assert np.array_equal(sc.agents.valid, sample.agents.valid)
    assert np.allclose(sc.agents.states, sample.agents.states)
    assert np.allclose(sc.ego, sample.ego)


def test_bad_folders_give_one_line_errors(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    good = _copy_log(root / "a_good")
    missing = _copy_log(root / "b_missing")
    (missing / EGO_POSES).unlink()
    truncated = _copy_log(root / "c_truncated")
    data = (truncated / ANNOTATIONS).read_bytes()
    (truncated / ANNOTATIONS).write_bytes(data[: len(data) // 3])
    assert (root / "NOTICE").is_file()  # a plain file next to the logs is skipped

    with pytest.raises(SahError) as e:
        load_av2_log(missing)
    msg = str(e.value)
    assert EGO_POSES in msg and "missing" in msg and "\n" not in msg
    with pytest.raises(SahError) as e:
        load_av2_log(truncated)
    msg = str(e.value)
    assert ANNOTATIONS in msg and "\n" not in msg

    scenarios, errors = load_av2_split(root)
    assert [sc.id for sc in scenarios] == [f"av2/{good.name}"]
    assert [Path(f).name for f, _ in errors] == ["b_missing", "c_truncated"]
    assert EGO_POSES in errors[0][1] and ANNOTATIONS in errors[1][1]
    assert all("\n" not in err for _, err in errors)


def test_corrupt_map_names_the_file(tmp_path):
    log = _copy_log(tmp_path / "log")
    path = find_map_file(log)
    path.write_text(path.read_text()[:1000])
    with pytest.raises(SahError) as e:
        load_av2_log(log)
    assert path.name in str(e.value) and "\n" not in str(e.value)


def test_local_poly_fit_recovers_derivatives():
    t = np.linspace(0.0, 2.0, 401)
    y = 1.0 + 2.0 * t + 0.75 * t**2
    fit = local_poly_fit(t, y[:, None], np.array([0.5, 1.0, 1.5]), 0.1, 2)
    assert np.allclose(fit[:, 1, 0], 2.0 + 1.5 * np.array([0.5, 1.0, 1.5]), atol=1e-6)
    assert np.allclose(fit[:, 2, 0], 1.5, atol=1e-5)
    single = local_poly_fit(np.array([0.0]), np.array([[3.0]]), np.array([0.0]), 0.1, 1)
    assert single[0, 0, 0] == pytest.approx(3.0) and single[0, 1, 0] == pytest.approx(0.0)


def test_render_sample(tmp_path, sample):
    out = render_scenario(sample, tmp_path / "av2.png")
    assert out.exists() and out.stat().st_size > 50_000
    from matplotlib.image import imread

    img = imread(out)
    assert img.shape[0] >= 700 and np.unique(img.reshape(-1, img.shape[-1])[::97], axis=0).shape[0] > 50


def test_ego_pose_gap_is_an_error(tmp_path):
    log = _copy_log(tmp_path / "log")
    poses = pd.read_feather(log / EGO_POSES)
    t = poses["timestamp_ns"]
    poses[(t < t.iloc[0] + 5e9) | (t > t.iloc[0] + 5.6e9)].reset_index(drop=True).to_feather(log / EGO_POSES)
    with pytest.raises(SahError, match="gap of 0.6"):
        load_av2_log(log)


def test_scenario_round_trips_through_mcap(tmp_path, sample):
    from sah_cli.scenario.io import load_scenario, save_scenario

    save_scenario(sample, tmp_path / "av2.mcap")
    again = load_scenario(tmp_path / "av2.mcap")
    assert again.digest == sample.digest and again.meta["city"] == "PIT"
