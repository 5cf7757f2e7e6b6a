"""Scenario logs on disk (``sah_cli.scenario.io``): exact round trip, MCAP layout, error handling."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
import shapely
from mcap.reader import make_reader
from mcap.writer import Writer
from shapely.geometry import Polygon

from sah_cli.map.model import Lane, LightProgram, RoadMap, Roadblock
from sah_cli.scenario import io as sio
from sah_cli.scenario.scenario import DT, HISTORY_STEPS, AgentTracks, Scenario
from sah_cli.types import AgentType, Behavior, LaneType, SahError, StateIdx, TurnKind


# ---------------------------------------------------------------------------------------------- fixtures
def _straight_lane(lane_id: int, y: float, x0: float, x1: float, **kw) -> Lane:
    x = np.arange(x0, x1 + 1e-9, 0.5)
    center = np.stack([x, np.full_like(x, y)], -1)
    return Lane(id=lane_id, centerline=center, left_boundary=center + [0.0, 1.75],
                right_boundary=center - [0.0, 1.75], width=3.5, **kw)


def _build_map() -> RoadMap:
    lanes = {
        1: _straight_lane(1, 0.0, 0.0, 100.0, speed_limit=13.41, roadblock=10, left=2, successors=(3,),
                          oncoming=None),
        2: _straight_lane(2, 3.5, 0.0, 100.0, speed_limit=float("nan"), roadblock=10, right=1,
                          lane_type=LaneType.BUS),
        3: _straight_lane(3, 0.0, 100.0, 130.0, speed_limit=11.176, roadblock=20, predecessors=(1,),
                          is_connector=True, turn=TurnKind.STRAIGHT, light_group=101, intersection=5),
    }
    roadblocks = {10: Roadblock(10, (2, 1)), 20: Roadblock(20, (3,), is_connector=True, intersection=5)}
    junction = Polygon([(100, -6), (130, -6), (130, 9.5), (100, 9.5)],
                       [[(112, 1.5), (118, 1.5), (118, 2.5), (112, 2.5)]])  # with a traffic island hole
    return RoadMap(
        name="synthetic/1",
        lanes=lanes,
        roadblocks=roadblocks,
        intersections={5: junction},
        crosswalks=(shapely.box(96.0, -2.0, 99.0, 5.5),),
        carparks=(Polygon([(20.0, 6.0), (40.0, 6.0), (40.0, 20.0), (20.0, 20.0)]),),
        light_programs={5: LightProgram(5, ((101,), (102,)), (20.0, 15.5), yellow_s=3.0, all_red_s=1.5,
                                        offset_s=3.3)},
        left_hand=False,
        extra_drivable=(shapely.box(0.0, -4.0, 10.0, -1.75),),
    )


def _build_scenario(road_map: RoadMap) -> Scenario:
    duration = 3.0
    t_count = HISTORY_STEPS + int(round(duration / DT)) + 1
    t = (np.arange(t_count) - HISTORY_STEPS) * DT
    ego = np.zeros((t_count, len(StateIdx)))
    ego[:, StateIdx.X] = 40.0 + 8.3 * t + 0.2 * t**2
    ego[:, StateIdx.Y] = 0.01 * np.sin(t)
    ego[:, StateIdx.YAW] = 0.001 * np.cos(t)
    ego[:, StateIdx.VX] = 8.3 + 0.4 * t
    ego[:, StateIdx.AX] = 0.4
    ego[:, StateIdx.STEER] = 1e-4 * t
    ego[:, StateIdx.YAW_RATE] = -0.001 * np.sin(t)

    states = np.full((3, t_count, 5), np.nan)
    valid = np.ones((3, t_count), bool)
    # vehicle on lane 2, appearing 0.5 s into the history (nan states while not valid)
    valid[0, :5] = False
    states[0, 5:, 0] = 30.0 + 9.1 * t[5:]
    states[0, 5:, 1] = 3.5
    states[0, 5:, 2] = 0.0
    states[0, 5:, 3] = 9.1
    states[0, 5:, 4] = 0.0
    # pedestrian waiting at the crosswalk
    states[1] = [97.5, -2.0, np.pi / 2, 0.0, 0.0]
    # traffic cone
    states[2] = [60.0, -1.2, 0.3, 0.0, 0.0]
    agents = AgentTracks(
        ids=np.array([7, 8, 9]),
        types=np.array([AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.TRAFFIC_CONE]),
        size=np.array([[4.8, 1.9, 1.6], [0.6, 0.6, 1.75], [0.5, 0.5, 0.8]]),
        states=states,
        valid=valid,
        behavior=np.array([Behavior.CAUTIOUS, Behavior.DEFAULT, Behavior.STOPPED]),
        lanes=((2,), (), ()),
        trigger_distance=np.array([np.nan, 25.0, np.nan]),
        ped_path=np.array([[np.nan] * 4, [97.5, -2.0, 97.5, 5.5], [np.nan] * 4]),
        cross_time=np.array([np.nan, 5.36, np.nan]),
    )
    groups = np.array(road_map.light_groups)
    ref = ego[HISTORY_STEPS:, :3]
    return Scenario(
        id="val/jaywalker/0003", type="jaywalker", town="boston", seed=123456789, duration_s=duration,
        map=road_map, ego=ego, agents=agents, light_groups=groups,
        light_states=road_map.light_states(t), route=(10, 20), goal=np.array([125.0, 0.0, 0.0]),
        goal_lanes=(3,), expert_reference=ref, obstacle_points=np.array([[97.5, 5.5], [60.0, -1.2]]),
        agent_behavior=Behavior.CAUTIOUS, early_stop=True,
        meta={"gap_m": 12.5, "density": "low", "lead_ids": [7], "recipe": {"k": 3, "ok": True}},
    )


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return _build_scenario(_build_map())


@pytest.fixture(scope="module")
def saved(scenario, tmp_path_factory):
    path = tmp_path_factory.mktemp("saved") / "scenario.mcap"
    sio.save_scenario(scenario, path, generator_version="test-1.2")
    return path


def _write_mcap(path, metadata: dict[str, str] | None, messages: list[tuple[str, bytes]]) -> None:
    """A hand-made MCAP with json channels (one per distinct topic)."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        if metadata is not None:
            w.add_metadata("sah", metadata)
        schema = w.register_schema("any", "jsonschema", b"{}")
        channels: dict[str, int] = {}
        for k, (topic, data) in enumerate(messages):
            if topic not in channels:
                channels[topic] = w.register_channel(topic, "json", schema)
            w.add_message(channels[topic], log_time=k, data=data, publish_time=k)
        w.finish()


def _messages(path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    with open(path, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages():
            out.setdefault(ch.topic, []).append(msg.data)
    return out


def _assert_one_line_error(exc: pytest.ExceptionInfo, path, *fragments: str) -> None:
    text = str(exc.value)
    assert str(path) in text
    assert "\n" not in text
    for frag in fragments:
        assert frag in text, text


def _arrays_equal(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


# ---------------------------------------------------------------------------------------------- round trip
def test_round_trip_is_exact(scenario, saved):
    back = sio.load_scenario(saved)
    assert back.digest == scenario.digest
    for name in ("id", "type", "town", "seed", "duration_s", "route", "goal_lanes", "agent_behavior",
                 "early_stop", "dt", "meta"):
        assert getattr(back, name) == getattr(scenario, name), name
    for name in ("ego", "light_groups", "light_states", "goal", "expert_reference", "obstacle_points"):
        assert _arrays_equal(getattr(back, name), getattr(scenario, name)), name
    for name in ("ids", "types", "size", "states", "valid", "behavior", "trigger_distance", "ped_path",
                 "cross_time"):
        assert _arrays_equal(getattr(back.agents, name), getattr(scenario.agents, name)), name
    assert back.agents.lanes == scenario.agents.lanes
    assert np.isnan(back.agents.states[0, 0]).all() and back.agents.trigger_distance[1] == 25.0


def test_map_round_trip_is_exact(scenario, saved):
    a, b = scenario.map, sio.load_scenario(saved).map
    assert (b.name, b.left_hand) == (a.name, a.left_hand)
    assert list(b.lanes) == list(a.lanes)
    for lid, lane in a.lanes.items():
        other = b.lanes[lid]
        for f in dataclasses.fields(Lane):
            x, y = getattr(lane, f.name), getattr(other, f.name)
            if isinstance(x, np.ndarray):
                assert _arrays_equal(x, y), (lid, f.name)
            elif isinstance(x, float) and np.isnan(x):
                assert np.isnan(y), (lid, f.name)
            else:
                assert x == y and type(x) is type(y), (lid, f.name, x, y)
    assert np.isnan(b.lanes[2].speed_limit) and b.lanes[3].turn is TurnKind.STRAIGHT
    assert {k: (r.lanes, r.is_connector, r.intersection) for k, r in b.roadblocks.items()} == \
        {k: (r.lanes, r.is_connector, r.intersection) for k, r in a.roadblocks.items()}
    assert list(b.intersections) == [5]
    assert b.intersections[5].wkb == a.intersections[5].wkb and len(b.intersections[5].interiors) == 1
    for name in ("crosswalks", "carparks", "extra_drivable"):
        assert [p.wkb for p in getattr(b, name)] == [p.wkb for p in getattr(a, name)], name
    pa, pb = a.light_programs[5], b.light_programs[5]
    assert dataclasses.astuple(pa) == dataclasses.astuple(pb)
    t = np.arange(0.0, 90.0, 0.7)
    assert np.array_equal(a.light_states(t), b.light_states(t))
    assert b.route_lanes(1, 3) == [1, 3]


def test_map_message_has_every_model_field(saved):
    """Guards against a field added to the map model but forgotten by the serialiser."""
    doc = json.loads(_messages(saved)["/map"][0])
    assert {f.name for f in dataclasses.fields(RoadMap)} <= set(doc)
    lane_keys = set(doc["lanes"][0])
    assert {f.name for f in dataclasses.fields(Lane)} <= lane_keys
    assert {f.name for f in dataclasses.fields(Roadblock)} <= set(doc["roadblocks"][0])
    assert {f.name for f in dataclasses.fields(LightProgram)} <= set(doc["light_programs"][0])
    # full float precision, not rounded
    assert doc["lanes"][0]["centerline"][3] == [1.5, 0.0]
    assert doc["lanes"][1]["speed_limit"] == "NaN"


def test_file_is_a_readable_mcap_with_the_documented_layout(scenario, saved):
    with open(saved, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic: ch for ch in summary.channels.values()}
        assert set(topics) == {"/map", "/scenario", "/ego"}
        assert all(ch.message_encoding == "json" for ch in topics.values())
        schemas = {summary.schemas[ch.schema_id].name for ch in topics.values()}
        assert schemas == {"sah.RoadMap", "sah.Scenario", "sah.EgoState"}
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
        records = [m for m in reader.iter_metadata() if m.name == "sah"]
        assert len(records) == 1 and records[0].metadata["digest"] == scenario.digest
        ego = [json.loads(m.data) for _s, _c, m in reader.iter_messages(topics=["/ego"])]
    assert len(ego) == scenario.num_steps == 51
    assert ego[0]["t"] == pytest.approx(-2.0) and ego[HISTORY_STEPS]["t"] == 0.0
    assert ego[-1]["t"] == pytest.approx(3.0)
    assert [e["x"] for e in ego] == scenario.ego[:, StateIdx.X].tolist()
    assert set(ego[0]) == {"t", "x", "y", "yaw", "vx"}


def test_read_metadata(scenario, saved):
    md = sio.read_metadata(saved)
    assert md["schema_version"] == sio.SCHEMA_VERSION == 1
    assert md["scenario_id"] == scenario.id and md["scenario_type"] == "jaywalker"
    assert md["town"] == "boston" and md["seed"] == 123456789 and md["duration_s"] == 3.0
    assert md["generator_version"] == "test-1.2" and md["digest"] == scenario.digest
    assert md["num_steps"] == 51 and md["map_name"] == "synthetic/1"


def test_generator_version_defaults_to_empty(scenario, tmp_path):
    path = tmp_path / "s.mcap"
    sio.save_scenario(scenario, path)
    assert sio.read_metadata(path)["generator_version"] == ""


def test_empty_agents_round_trip(scenario, tmp_path):
    empty = dataclasses.replace(scenario, agents=AgentTracks.empty(scenario.num_steps),
                                obstacle_points=np.zeros((0, 2)), meta={})
    path = tmp_path / "empty.mcap"
    sio.save_scenario(empty, path)
    back = sio.load_scenario(path)
    assert back.digest == empty.digest and back.agents.num_agents == 0
    assert back.agents.states.shape == (0, 51, 5) and back.obstacle_points.shape == (0, 2)


# ---------------------------------------------------------------------------------------------- errors
def test_missing_file(tmp_path):
    path = tmp_path / "nope.mcap"
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "no such file")
    with pytest.raises(SahError, match="no such file"):
        sio.read_metadata(path)


@pytest.mark.parametrize("fraction", [0.5, 0.99])
def test_truncated_file(saved, tmp_path, fraction):
    data = saved.read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "truncated")
    with pytest.raises(SahError, match="truncated"):
        sio.read_metadata(path)


def test_file_missing_only_the_last_bytes_is_truncated(saved, tmp_path):
    path = tmp_path / "cut.mcap"
    path.write_bytes(saved.read_bytes()[:-3])
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "truncated")


def test_damaged_chunk(saved, tmp_path):
    data = bytearray(saved.read_bytes())
    mid = len(data) // 3
    data[mid: mid + 64] = bytes(64)
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path)


@pytest.mark.parametrize("content", [
    np.random.default_rng(0).bytes(4096),
    b"id,type\n1,jaywalker\n",
    b"\x89PNG\r\n\x1a\n" + bytes(200),
])
def test_foreign_file(tmp_path, content):
    path = tmp_path / "foreign.mcap"
    path.write_bytes(content)
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "not an MCAP file")


def test_empty_file(tmp_path):
    path = tmp_path / "empty.mcap"
    path.write_bytes(b"")
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "empty")


def test_folder_instead_of_file(tmp_path):
    with pytest.raises(SahError) as exc:
        sio.load_scenario(tmp_path)
    _assert_one_line_error(exc, tmp_path, "folder")


def test_mcap_without_sah_metadata(tmp_path):
    path = tmp_path / "other.mcap"
    _write_mcap(path, None, [("/imu", b'{"ax": 0.1}'), ("/imu", b'{"ax": 0.2}')])
    with open(path, "rb") as f:  # a valid MCAP for the mcap library
        assert len(list(make_reader(f).iter_messages())) == 2
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "not a sah scenario log")
    with pytest.raises(SahError, match="not a sah scenario log"):
        sio.read_metadata(path)


def test_mcap_without_scenario_channel(saved, tmp_path):
    md = {k: str(v) for k, v in sio.read_metadata(saved).items()}
    path = tmp_path / "partial.mcap"
    _write_mcap(path, md, [("/map", _messages(saved)["/map"][0])])
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "not a sah scenario log", "/scenario")


def test_other_schema_version(scenario, tmp_path, monkeypatch):
    path = tmp_path / "future.mcap"
    monkeypatch.setattr(sio, "SCHEMA_VERSION", 2)
    sio.save_scenario(scenario, path)
    monkeypatch.undo()
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "schema version 2, this sah reads 1; regenerate it")
    with pytest.raises(SahError, match="schema version 2"):
        sio.read_metadata(path)
    assert sio.read_metadata(path, check_version=False)["schema_version"] == 2


@pytest.mark.parametrize("payload", [b"{not json", b"[1, 2, 3]", b'{"schema_version": 1}', b"\xff\xfe"])
def test_undecodable_scenario_message(saved, tmp_path, payload):
    md = {k: str(v) for k, v in sio.read_metadata(saved).items()}
    path = tmp_path / "bad.mcap"
    _write_mcap(path, md, [("/map", _messages(saved)["/map"][0]), ("/scenario", payload)])
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "/scenario")


def test_bad_array_in_scenario_message(saved, tmp_path):
    msgs = _messages(saved)
    doc = json.loads(msgs["/scenario"][0])
    doc["arrays"]["ego"]["shape"] = [50, 11]  # data holds 51 rows
    md = {k: str(v) for k, v in sio.read_metadata(saved).items()}
    path = tmp_path / "bad.mcap"
    _write_mcap(path, md, [("/map", msgs["/map"][0]), ("/scenario", json.dumps(doc).encode())])
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "corrupt /scenario message")


def test_digest_mismatch(saved, tmp_path):
    msgs = _messages(saved)
    md = {k: str(v) for k, v in sio.read_metadata(saved).items()}
    md["digest"] = "0" * 16
    path = tmp_path / "edited.mcap"
    _write_mcap(path, md, [("/map", msgs["/map"][0]), ("/scenario", msgs["/scenario"][0])])
    with pytest.raises(SahError) as exc:
        sio.load_scenario(path)
    _assert_one_line_error(exc, path, "digest")


# ---------------------------------------------------------------------------------------------- atomic save
def test_save_leaves_no_temporary_files_and_replaces(scenario, tmp_path):
    path = tmp_path / "logs" / "s.mcap"  # the folder is created
    sio.save_scenario(scenario, path)
    first = path.read_bytes()
    other = dataclasses.replace(scenario, seed=7)
    sio.save_scenario(other, path)
    assert os.listdir(path.parent) == ["s.mcap"]
    assert path.read_bytes() != first
    assert sio.load_scenario(path).digest == other.digest != scenario.digest


def test_failed_save_keeps_the_old_file(scenario, tmp_path, monkeypatch):
    path = tmp_path / "s.mcap"
    sio.save_scenario(scenario, path)
    before = path.read_bytes()

    def crash(f, *_args):
        f.write(b"\x89MCAP0\r\n half a file")
        raise RuntimeError("simulated crash")

    monkeypatch.setattr(sio, "_write_records", crash)
    with pytest.raises(RuntimeError, match="simulated crash"):
        sio.save_scenario(dataclasses.replace(scenario, seed=8), path)
    assert os.listdir(tmp_path) == ["s.mcap"]
    assert path.read_bytes() == before


def test_save_to_unwritable_place(scenario, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SahError) as exc:
        sio.save_scenario(scenario, blocker / "s.mcap")  # parent is a file
    _assert_one_line_error(exc, blocker / "s.mcap", "cannot write")
