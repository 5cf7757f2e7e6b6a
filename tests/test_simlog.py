"""Simulation logs (sah_cli.sim.simlog): MCAP round trip, Foxglove schemas, damaged files, render."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from mcap.reader import make_reader

from sah_cli.planners.log_replay import LogReplayPlanner
from sah_cli.scenario.io import save_scenario
from sah_cli.sim import simlog
from sah_cli.sim.controllers import build_controller
from sah_cli.sim.loop import RunInfo, run_scenario
from sah_cli.sim.observations import build_observation
from sah_cli.sim.runview import find_collisions, render_sim_run
from sah_cli.sim.simlog import (
    LOG_EPOCH_NS,
    SimLog,
    read_sim_log,
    write_sim_log,
)
from sah_cli.sim.types import PACIFICA, AgentHistory, SimRun, Trajectory
from sah_cli.types import AgentType, SahError

STEPS = 30


class _Annotated:
    """LogReplayPlanner plus a mode and four laterally shifted proposals (what SAH-Drive logs)."""

    name = "log_replay_annotated"

    def __init__(self, inner):
        self.inner = inner

    def initialize(self, init):
        self.inner.initialize(init)

    def compute_trajectory(self, inp):
        tr = self.inner.compute_trajectory(inp)
        xyz = tr.states[:, :3]
        normal = np.stack([-np.sin(xyz[:, 2]), np.cos(xyz[:, 2])], 1)
        props = np.stack([np.concatenate([xyz[:, :2] + o * normal, xyz[:, 2:]], 1) for o in (-2, -1, 1, 2)])
        return Trajectory(states=tr.states, dt=tr.dt, mode="learning" if inp.iteration % 3 == 0 else "rule",
                          proposals=props)


def _simulate(sc, planner):
    return run_scenario(sc, planner, build_observation("nonreactive"), build_controller("two_stage"),
                        max_steps=STEPS, keep_trajectories=True)


METRICS = {"score": 0.875, "no_ego_at_fault_collisions": 1.0, "ttc": float("nan"), "steps": np.int64(30),
           "nested": {"progress": np.float64(0.5), "ok": np.bool_(True), "inf": float("inf")}}


@pytest.fixture(scope="module")
def sim(small_val14):
    sc = next(s for s in small_val14 if s.type == "high_magnitude_speed")  # moving from the start
    run, info = _simulate(sc, _Annotated(LogReplayPlanner(sc)))
    return sc, run, info


@pytest.fixture(scope="module")
def log_path(sim, tmp_path_factory):
    sc, run, info = sim
    path = tmp_path_factory.mktemp("simlog") / "logs" / "run.mcap"
    assert write_sim_log(path, sc, run, info, planner="log_replay", observation="nonreactive",
                         metrics=METRICS) == path
    return path


# ---------------------------------------------------------------------------- a tiny JSON Schema checker
_JSON_TYPES = ("object", "array", "string", "number", "integer", "boolean", "null")
_KEYWORDS = {"$schema", "$comment", "title", "description", "type", "properties", "required", "items", "oneOf",
             "const", "minimum", "maximum", "contentEncoding", "additionalProperties"}


def check_schema(s, where="#"):
    """A structural check that ``s`` is a JSON Schema using only the keywords we rely on."""
    assert isinstance(s, dict), where
    assert not set(s) - _KEYWORDS, f"{where}: unknown keywords {set(s) - _KEYWORDS}"
    if "type" in s:
        types = s["type"] if isinstance(s["type"], list) else [s["type"]]
        assert types and all(t in _JSON_TYPES for t in types), f"{where}: bad type {s['type']}"
    for key in ("title", "description", "$comment", "$schema", "contentEncoding"):
        assert key not in s or isinstance(s[key], str), f"{where}: {key} must be a string"
    if "properties" in s:
        assert isinstance(s["properties"], dict), where
        for name, sub in s["properties"].items():
            check_schema(sub, f"{where}/properties/{name}")
    if "required" in s:
        req = s["required"]
        assert isinstance(req, list) and len(set(req)) == len(req), where
        assert set(req) <= set(s.get("properties", {})), f"{where}: required {set(req) - set(s['properties'])}"
    if "items" in s:
        check_schema(s["items"], f"{where}/items")
    if "oneOf" in s:
        assert isinstance(s["oneOf"], list) and s["oneOf"], where
        for k, sub in enumerate(s["oneOf"]):
            check_schema(sub, f"{where}/oneOf/{k}")
    if "additionalProperties" in s and not isinstance(s["additionalProperties"], bool):
        check_schema(s["additionalProperties"], f"{where}/additionalProperties")
    for key in ("minimum", "maximum"):
        assert key not in s or isinstance(s[key], (int, float)), where


def _is(v, t):
    if t == "integer":
        return isinstance(v, int) and not isinstance(v, bool)
    if t == "number":
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    return isinstance(v, {"object": dict, "array": list, "string": str, "boolean": bool, "null": type(None)}[t])


def validate(v, s, where="$"):
    """Validate ``v`` against ``s``; objects with declared properties may not carry other keys."""
    if "type" in s:
        types = s["type"] if isinstance(s["type"], list) else [s["type"]]
        assert any(_is(v, t) for t in types), f"{where}: {v!r:.60} is not {s['type']}"
    if "const" in s:
        assert v == s["const"] and type(v) is type(s["const"]), f"{where}: {v!r} != {s['const']!r}"
    if "oneOf" in s:
        ok = 0
        for sub in s["oneOf"]:
            try:
                validate(v, sub, where)
                ok += 1
            except AssertionError:
                pass
        assert ok == 1, f"{where}: {v!r:.60} matches {ok} of oneOf"
    if "minimum" in s:
        assert v >= s["minimum"], f"{where}: {v} < {s['minimum']}"
    if "maximum" in s:
        assert v <= s["maximum"], f"{where}: {v} > {s['maximum']}"
    if isinstance(v, dict):
        props = s.get("properties", {})
        missing = set(s.get("required", ())) - set(v)
        assert not missing, f"{where}: missing {missing}"
        extra = s.get("additionalProperties")
        for key, item in v.items():
            if key in props:
                validate(item, props[key], f"{where}.{key}")
            elif isinstance(extra, dict):
                validate(item, extra, f"{where}.{key}")
            else:
                assert not props or extra is True, f"{where}: undeclared field {key!r}"
    if isinstance(v, list) and "items" in s:
        for k, item in enumerate(v):
            validate(item, s["items"], f"{where}[{k}]")


def _read_all(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs = [(c.topic, m.log_time, json.loads(m.data), c.message_encoding) for _, c, m in reader.iter_messages()]
    return summary, msgs


# ---------------------------------------------------------------------------- tests
def test_round_trip_is_exact(sim, log_path):
    sc, run, info = sim
    log = read_sim_log(log_path)
    assert isinstance(log, SimLog) and log.path == log_path
    assert log.ego.dtype == np.float64 and np.array_equal(log.ego, run.ego)
    assert log.num_steps == run.num_steps == STEPS + 1
    for name in ("ids", "types", "size", "states", "valid"):
        got, want = getattr(log.agents, name), getattr(run.agents, name)
        assert got.dtype == want.dtype and np.array_equal(got, want), name
    assert np.array_equal(log.light_states, run.light_states) and log.light_states.dtype == np.uint8
    assert np.array_equal(log.light_groups, sc.light_groups)
    assert len(log.trajectories) == len(info.trajectories) == STEPS
    for got, tr in zip(log.trajectories, info.trajectories):
        assert got.shape == (len(tr.states), 3) and np.array_equal(got, tr.states[:, :3])
    assert log.modes == info.modes and set(log.modes) == {"learning", "rule"}
    assert log.planner_ms == info.planner_ms  # exact floats
    for got, tr in zip(log.proposals, info.trajectories):
        assert got.shape == tr.proposals.shape[:2] + (2,)
        assert np.abs(got - tr.proposals[..., :2]).max() <= 5e-4  # the viewer channel, 1 mm
    meta = log.metadata
    assert meta["schema_version"] == simlog.SIM_LOG_SCHEMA_VERSION
    assert meta["scenario"]["id"] == sc.id and meta["scenario"]["type"] == sc.type
    assert meta["scenario"]["digest"] == sc.digest
    assert (meta["planner"], meta["observation"], meta["dt"]) == ("log_replay", "nonreactive", run.dt)
    m = meta["metrics"]
    assert m["score"] == 0.875 and m["steps"] == 30 and math.isnan(m["ttc"])
    assert m["nested"] == {"progress": 0.5, "ok": True, "inf": math.inf}
    back = log.to_run()
    assert isinstance(back, SimRun) and np.array_equal(back.ego, run.ego) and back.ended_early == run.ended_early


def test_run_without_trajectories_or_metrics(sim, tmp_path):
    sc, run, info = sim
    bare = RunInfo(planner_ms=list(info.planner_ms), modes=[None] * len(info.modes))
    path = write_sim_log(tmp_path / "bare.mcap", sc, run, bare, planner="p", observation="o")
    log = read_sim_log(path)
    assert log.trajectories == [] and log.proposals == [None] * STEPS and log.modes == [None] * STEPS
    assert log.metadata["metrics"] is None and np.array_equal(log.ego, run.ego)
    topics = {t for t, *_ in _read_all(path)[1]}
    assert "/plan/trajectory" not in topics and "/plan/proposals" not in topics
    with pytest.raises(ValueError, match="modes"):
        write_sim_log(tmp_path / "bad.mcap", sc, run, RunInfo(planner_ms=[1.0]), planner="p", observation="o")


FOXGLOVE = {"/map": "foxglove.SceneUpdate", "/scene/paths": "foxglove.SceneUpdate",
            "/tf": "foxglove.FrameTransform", "/scene/ego": "foxglove.SceneUpdate",
            "/scene/agents": "foxglove.SceneUpdate", "/scene/lights": "foxglove.SceneUpdate",
            "/plan/trajectory": "foxglove.SceneUpdate", "/plan/proposals": "foxglove.SceneUpdate"}
SAH = {"/sah/metadata": "sah.SimMetadata", "/sah/ego_state": "sah.EgoState", "/sah/agents": "sah.AgentStates",
       "/sah/lights": "sah.LightStates", "/sah/planner": "sah.PlannerStep"}


def test_channels_schemas_and_messages(sim, log_path):
    sc, run, info = sim
    summary, msgs = _read_all(log_path)
    channels = {c.topic: c for c in summary.channels.values()}
    assert {t: summary.schemas[c.schema_id].name for t, c in channels.items()} == {**FOXGLOVE, **SAH}
    schemas = {}
    for topic, ch in channels.items():
        sch = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "json" and sch.encoding == "jsonschema"
        doc = json.loads(sch.data)
        check_schema(doc)
        assert doc["title"] == sch.name and doc["type"] == "object"
        schemas[topic] = doc
    counts: dict[str, int] = {}
    for topic, log_time, doc, enc in msgs:
        assert enc == "json"
        validate(doc, schemas[topic], topic)
        counts[topic] = counts.get(topic, 0) + 1
        if "step" in doc:
            assert log_time == LOG_EPOCH_NS + round(doc["step"] * run.dt * 1e9)
        stamp = doc.get("timestamp") or (doc.get("entities") or [{}])[0].get("timestamp")
        if stamp is not None:
            assert stamp["sec"] * 10**9 + stamp["nsec"] == log_time, topic
        if topic == "/tf":
            q = doc["rotation"]
            assert abs(math.hypot(q["x"], q["y"], q["z"], q["w"]) - 1.0) < 1e-5
    T = run.num_steps
    assert counts["/sah/metadata"] == counts["/map"] == counts["/scene/paths"] == 1
    assert counts["/tf"] == counts["/scene/ego"] == counts["/scene/agents"] == counts["/sah/ego_state"] == T
    assert counts["/sah/planner"] == counts["/plan/trajectory"] == counts["/plan/proposals"] == STEPS
    assert 1 <= counts["/scene/lights"] <= T
    assert summary.statistics.chunk_count > 1  # small chunks
    assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
    # the map really holds lane lines, and every valid agent is drawn once per step
    map_doc = next(d for t, _, d, _ in msgs if t == "/map")
    assert sum(len(ln["points"]) for ln in map_doc["entities"][0]["lines"]) > 100
    agent_scenes = [d for t, _, d, _ in msgs if t == "/scene/agents"]
    assert [len(d["entities"]) for d in agent_scenes] == run.agents.valid.sum(0).tolist()
    assert all(d["deletions"][0]["type"] == 1 for d in agent_scenes)


def test_foxglove_schema_fields_match_the_published_ones():
    """Field names as published in foxglove-sdk schemas/jsonschema (checked by hand against it)."""
    su = simlog.SCENE_UPDATE_SCHEMA
    ent = su["properties"]["entities"]["items"]
    assert set(su["properties"]) == {"deletions", "entities"}
    assert set(ent["properties"]) == set(ent["required"]) == {
        "timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes", "spheres",
        "cylinders", "lines", "triangles", "texts", "models"}
    prims = {k: ent["properties"][k]["items"] for k in ("arrows", "cubes", "spheres", "cylinders", "lines",
                                                          "triangles", "texts", "models")}
    assert {k: v["title"] for k, v in prims.items()} == {
        "arrows": "foxglove.ArrowPrimitive", "cubes": "foxglove.CubePrimitive", "spheres": "foxglove.SpherePrimitive",
        "cylinders": "foxglove.CylinderPrimitive", "lines": "foxglove.LinePrimitive",
        "triangles": "foxglove.TriangleListPrimitive", "texts": "foxglove.TextPrimitive",
        "models": "foxglove.ModelPrimitive"}
    assert set(prims["cubes"]["required"]) == {"pose", "size", "color"}
    assert set(prims["lines"]["required"]) == {"type", "pose", "thickness", "scale_invariant", "points", "color",
                                               "colors", "indices"}
    assert [o["const"] for o in prims["lines"]["properties"]["type"]["oneOf"]] == [0, 1, 2]
    pose = prims["cubes"]["properties"]["pose"]
    assert pose["title"] == "foxglove.Pose" and set(pose["properties"]["orientation"]["required"]) == set("xyzw")
    assert set(su["properties"]["deletions"]["items"]["required"]) == {"timestamp", "type", "id"}
    ft = simlog.FRAME_TRANSFORM_SCHEMA
    assert set(ft["required"]) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert ft["properties"]["timestamp"]["title"] == "time"
    assert set(ft["properties"]["timestamp"]["properties"]) == {"sec", "nsec"}


def test_same_run_gives_identical_bytes(sim, log_path, tmp_path):
    sc, run, info = sim
    again = write_sim_log(tmp_path / "again.mcap", sc, run, info, planner="log_replay", observation="nonreactive",
                          metrics=METRICS)
    assert again.read_bytes() == log_path.read_bytes()
    # the simulation itself is deterministic: a second run differs only in the measured planner times
    run2, info2 = _simulate(sc, _Annotated(LogReplayPlanner(sc)))
    info2 = replace(info2, planner_ms=list(info.planner_ms))
    third = write_sim_log(tmp_path / "third.mcap", sc, run2, info2, planner="log_replay", observation="nonreactive",
                          metrics=METRICS)
    assert third.read_bytes() == log_path.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again.mcap", "third.mcap"]  # no temporary files


def _one_line_error(path):
    with pytest.raises(SahError) as exc:
        read_sim_log(path)
    text = str(exc.value)
    assert str(path) in text and "\n" not in text
    return text


def test_damaged_and_foreign_files(sim, log_path, tmp_path):
    sc, run, info = sim
    data = log_path.read_bytes()
    for cut in (len(data) // 2, len(data) - 1, len(data) - 40, 12, 3):
        bad = tmp_path / f"cut{cut}.mcap"
        bad.write_bytes(data[:cut])
        _one_line_error(bad)
    # a flipped byte is either detected (one-line error) or provably harmless: never silently wrong
    good = read_sim_log(log_path)
    detected = 0
    for where in (len(data) // 3, len(data) // 2, 2 * len(data) // 3):
        flipped = bytearray(data)
        flipped[where] ^= 0xFF
        bad = tmp_path / f"flipped{where}.mcap"
        bad.write_bytes(bytes(flipped))
        try:
            back = read_sim_log(bad)
        except SahError as exc:
            assert str(bad) in str(exc) and "\n" not in str(exc)
            detected += 1
        else:
            np.testing.assert_array_equal(back.ego, good.ego)
            np.testing.assert_array_equal(back.agents.states, good.agents.states)
    assert detected >= 1
    (tmp_path / "notes.mcap").write_text("this is not an MCAP file\n")
    assert "not an MCAP file" in _one_line_error(tmp_path / "notes.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    _one_line_error(tmp_path / "empty.mcap")
    assert "no such file" in _one_line_error(tmp_path / "missing.mcap")
    save_scenario(sc, tmp_path / "scenario.mcap")  # a valid MCAP, but a scenario log
    assert "not a sah simulation log" in _one_line_error(tmp_path / "scenario.mcap")


def test_failed_write_leaves_nothing(sim, tmp_path, monkeypatch):
    sc, run, info = sim

    def boom(f, *args):
        f.write(b"\x89MCAP0\r\n partial")
        raise RuntimeError("crash while writing")

    monkeypatch.setattr(simlog, "_write_records", boom)
    with pytest.raises(RuntimeError):
        write_sim_log(tmp_path / "run.mcap", sc, run, info, planner="p", observation="o")
    assert list(tmp_path.iterdir()) == []


def _straight_run(agent_states, types=(AgentType.VEHICLE,)):
    """Ego along +x at 5 m/s for 30 steps; agents [N, T, 5] (always valid)."""
    T = 31
    ego = np.zeros((T, 11))
    ego[:, 0] = 5.0 * 0.1 * np.arange(T)
    ego[:, 3] = 5.0
    n = len(agent_states)
    agents = AgentHistory(ids=np.arange(100, 100 + n), types=np.array(types, np.int64),
                          size=np.tile([4.5, 2.0, 1.6], (n, 1)), states=agent_states, valid=np.ones((n, T), bool))
    return SimRun(ego=ego, agents=agents, light_states=np.zeros((T, 0), np.uint8))


def test_find_collisions_marks_front_and_rear_contacts():
    T = 31
    parked = np.zeros((T, 5))
    parked[:, 0] = 12.0  # the ego front (rear axle + 4.05 m) reaches x = 9.75 at step 23
    chaser = np.zeros((T, 5))
    chaser[:, 0] = -8.0 + 7.0 * 0.1 * np.arange(T)  # catches the ego from behind at 7 m/s (step 24)
    chaser[:, 3] = 7.0
    chaser[:, 1] = 0.0
    run = _straight_run(np.stack([parked, chaser]), types=(AgentType.VEHICLE, AgentType.VEHICLE))
    found = find_collisions(run)
    by_agent = {c.agent_id: c for c in found}
    assert set(by_agent) == {100, 101}
    front, rear = by_agent[100], by_agent[101]
    assert front.at_fault and not rear.at_fault
    ego_front = run.ego[:, 0] + PACIFICA.front_length
    assert front.step == int(np.argmax(ego_front >= 12.0 - 2.25))
    assert 9.0 < front.xy[0] < 10.5 and abs(front.xy[1]) < 1.2
    assert len(found) == 2  # one contact each, not one per overlapping step


def test_render_sim_run(sim, log_path, tmp_path, small_val14):
    from matplotlib.image import imread

    sc, run, info = sim
    out = render_sim_run(sc, read_sim_log(log_path), tmp_path / "log.png")
    for path in (out, render_sim_run(sc, (run, info), tmp_path / "pair.png", step=10),
                 render_sim_run(sc, run, tmp_path / "run.png", trajectory=False)):
        data = path.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 40_000
        img = imread(path)
        assert img.shape[:2] == (800, 800) and img[..., :3].std() > 0.05
        assert len(np.unique(img[..., :3].reshape(-1, 3), axis=0)) > 500
    with pytest.raises(SahError, match="out of range"):
        render_sim_run(sc, run, tmp_path / "bad.png", step=run.num_steps)
    with pytest.raises(SahError, match="trajectory"):
        render_sim_run(sc, run, tmp_path / "bad.png", trajectory=np.zeros(3))
    with pytest.raises(SahError, match="not of"):
        render_sim_run(small_val14[1], read_sim_log(log_path), tmp_path / "bad.png")


def test_render_centres_on_the_first_at_fault_collision(sim, tmp_path, monkeypatch):
    sc, run, _ = sim
    # put a parked car just ahead of the ego's position at step 20, on its path
    k, ego = 20, run.ego
    yaw = ego[k, 2]
    ahead = ego[k, :2] + (PACIFICA.front_length + 1.0) * np.array([np.cos(yaw), np.sin(yaw)])
    T = run.num_steps
    car = np.zeros((1, T, 5))
    car[0, :, :2] = ahead
    car[0, :, 2] = yaw
    agents = AgentHistory(ids=[999], types=[AgentType.VEHICLE], size=[[4.5, 2.0, 1.6]], states=car,
                          valid=np.ones((1, T), bool))
    crash = SimRun(ego=ego, agents=agents, light_states=run.light_states, dt=run.dt)
    hits = find_collisions(crash)
    assert hits and hits[0].agent_id == 999 and hits[0].at_fault and hits[0].step <= k
    seen = {}
    import sah_cli.scenario.birdseye as render

    real = render.render_scenario

    def spy(scenario, path, **kw):
        seen.update(kw)
        return real(scenario, path, **kw)

    monkeypatch.setattr(render, "render_scenario", spy)
    render_sim_run(sc, crash, tmp_path / "crash.png")
    assert seen["sim_step"] == hits[0].step and seen["step"] == sc.start_index + hits[0].step
    assert np.allclose(seen["center"], hits[0].xy) and seen["radius"] == simlog.COLLISION_RADIUS
    assert np.allclose(seen["collisions"][0], hits[0].xy)
