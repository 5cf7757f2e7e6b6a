"""Simulation logs: one MCAP file per closed-loop run, readable by Foxglove and by sah.

Every channel uses message encoding ``json`` and a ``jsonschema`` schema. Log time is the
simulation time in ns from the fixed epoch :data:`LOG_EPOCH_NS` (step ``k`` is logged at
``LOG_EPOCH_NS + round(k * dt * 1e9)``), so the same run always gives the same bytes.

Channels (topic: schema name, how many messages):

- ``/sah/metadata`` (``sah.SimMetadata``, 1 at t = 0): schema version, scenario id/type/town/
  seed/digest, planner, observation, dt, step and call counts, ``ended_early``, the light groups,
  the table of agents (ids, types, sizes) and the metrics (non-finite floats as ``"NaN"`` /
  ``"Infinity"`` / ``"-Infinity"`` strings);
- ``/map`` (``foxglove.SceneUpdate``, 1 at t = 0): the lanes near the run as line primitives
  (boundaries, centerlines, connectors, crosswalk outlines);
- ``/scene/paths`` (``foxglove.SceneUpdate``, 1 at t = 0): the expert path, the whole driven path
  and the goal;
- ``/tf`` (``foxglove.FrameTransform``, 1 per step): ``map`` -> ``ego`` (the rear axle);
- ``/scene/ego`` and ``/scene/agents`` (``foxglove.SceneUpdate``, 1 per step): the ego box and
  one cube entity per simulated agent (``agent/<id>``, with type/speed metadata; every message
  first deletes the previous step's agents);
- ``/scene/lights`` (``foxglove.SceneUpdate``, every second and at every change, only when the
  map has signals): a sphere at the start of each signalled connector, coloured by its state;
- ``/plan/trajectory`` (``foxglove.SceneUpdate``, 1 per planner call, when the trajectories were
  kept): the chosen trajectory as a line strip;
- ``/plan/proposals`` (``foxglove.SceneUpdate``, 1 per planner call, only when the planner gave
  proposals): one line strip per proposal;
- ``/sah/ego_state`` (``sah.EgoState``, 1 per step): the 11 columns of :class:`StateIdx`;
- ``/sah/agents`` (``sah.AgentStates``, 1 per step): ids and ``[x, y, yaw, vx, vy]`` of the
  agents valid at the step;
- ``/sah/lights`` (``sah.LightStates``, 1 per step): light group ids and states;
- ``/sah/planner`` (``sah.PlannerStep``, 1 per planner call): mode, planner time [ms], the
  chosen trajectory's ``[x, y, yaw]`` rows (``null`` when not kept) and the planner's per-call
  trace (``RunInfo.frames``: SAH-Drive's steps, scores, weights, N and counters; ``null`` for
  planners without one).

The ``/sah/*`` channels carry the exact values (Python's float repr round-trips, so the arrays
read back bit-identical); the Foxglove channels are for viewing and are rounded to 1 mm (the
proposals read back from them as ``[P, K', 2]`` x, y). An MCAP metadata record named ``sah_sim``
holds the schema version and the identifying strings.

Writing is atomic (temporary file in the same folder, then ``os.replace``; an exception removes
the temporary file) and uses small zstd chunks (:data:`CHUNK_SIZE`) flushed as they close, so a
killed process leaves a hidden ``.<name>.<pid>.<hex>.tmp`` whose closed chunks MCAP tools can
recover (``mcap recover``); :func:`read_sim_log` itself refuses unfinished files.
Reading never returns a partly decoded log: every failure is a one-line :class:`SahError` naming
the file.

The Foxglove schemas and scenes are in :mod:`sah_cli.sim.foxglove`, the file codec in
:mod:`sah_cli.scenario.codec`; the collisions and the bird's-eye PNG of a run or a log in
:mod:`sah_cli.sim.runview`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from mcap.writer import CompressionType, Writer

from sah_cli.scenario.codec import (DECODE_ERRORS, NON_FINITE, RawMcap, atomic_write, brief, dec_float, dumps,
                                    enc_float, fail, read_mcap)
from sah_cli.scenario.scenario import Scenario
from sah_cli.sim import foxglove as fx
from sah_cli.sim.foxglove import EGO_FRAME, FRAME_TRANSFORM_SCHEMA, MAP_FRAME, SCENE_UPDATE_SCHEMA
from sah_cli.sim.loop import RunInfo
from sah_cli.sim.types import PACIFICA, AgentHistory, SimRun, rear_axle_to_center
from sah_cli.types import AGENT_STATE_DIM, EGO_STATE_DIM, SahError, StateIdx

__all__ = ["SIM_LOG_SCHEMA_VERSION", "LOG_EPOCH_NS", "TOPICS", "SimLog", "read_sim_log", "write_sim_log"]

SIM_LOG_SCHEMA_VERSION: int = 1
#: Log time of t = 0 (2023-11-14T22:13:20Z): a fixed, realistic-looking epoch for viewers.
LOG_EPOCH_NS: int = 1_700_000_000 * 1_000_000_000
METADATA_NAME = "sah_sim"
KIND = "sah.sim_log"
CHUNK_SIZE = 64 * 1024  # small chunks (~2 steps): a crash loses at most this much of the stream
_LIGHT_KEYFRAME = 10  # [steps] between full light scenes
COLLISION_RADIUS = 35.0  # [m] half-width of the close-up of a collision (sah_cli.sim.runview.render_sim_run)

T_METADATA = "/sah/metadata"
T_MAP = "/map"
T_PATHS = "/scene/paths"
T_TF = "/tf"
T_SCENE_EGO = "/scene/ego"
T_SCENE_AGENTS = "/scene/agents"
T_SCENE_LIGHTS = "/scene/lights"
T_PLAN = "/plan/trajectory"
T_PROPOSALS = "/plan/proposals"
T_EGO = "/sah/ego_state"
T_AGENTS = "/sah/agents"
T_LIGHTS = "/sah/lights"
T_PLANNER = "/sah/planner"

EGO_COLUMNS: tuple[str, ...] = tuple(s.name.lower() for s in StateIdx)


# ============================================================================ sah schemas
_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_FLOATISH = {"type": ["number", "string"], "description": "a number, or NaN / Infinity / -Infinity"}
_INT = {"type": "integer"}
_INT_LIST = {"type": "array", "items": _INT}
_ROWS = {"type": "array", "items": {"type": "array", "items": _FLOATISH}}


def _sah_schema(title: str, description: str, props: dict, required: list[str]) -> dict:
    return {"$schema": _DRAFT, "title": title, "description": description, "type": "object",
            "properties": props, "required": required}


_STEP = {"step": {"type": "integer", "minimum": 0, "description": "simulation step (0 = t = 0)"},
         "t": {"type": "number", "description": "simulation time [s]"}}

_SAH_METADATA = _sah_schema("sah.SimMetadata", "What was simulated, how, and its scores", {
    "schema_version": _INT, "kind": {"type": "string"},
    "scenario": {"type": "object", "properties": {
        "id": {"type": "string"}, "type": {"type": "string"}, "town": {"type": "string"}, "seed": _INT,
        "map_name": {"type": "string"}, "digest": {"type": "string"}, "duration_s": {"type": "number"}},
        "required": ["id", "type", "digest"]},
    "planner": {"type": "string"}, "observation": {"type": "string"},
    "dt": {"type": "number"}, "num_steps": _INT, "planner_calls": _INT, "trajectories_kept": {"type": "boolean"},
    "ended_early": {"type": "boolean"}, "log_epoch_ns": _INT,
    "ego_columns": {"type": "array", "items": {"type": "string"}},
    "light_groups": _INT_LIST,
    "agents": {"type": "object", "description": "every agent of the run, in row order", "properties": {
        "ids": _INT_LIST, "types": _INT_LIST,
        "size": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}},
        "required": ["ids", "types", "size"]},
    "metrics": {"type": ["object", "null"], "description": "metric name -> value (non-finite as strings)"},
}, ["schema_version", "kind", "scenario", "planner", "observation", "dt", "num_steps", "planner_calls",
    "ended_early", "light_groups", "agents"])

_SAH_EGO = _sah_schema("sah.EgoState", "Simulated ego state (rear axle, body-frame velocity) at one step",
                       {**_STEP, **{c: _FLOATISH for c in EGO_COLUMNS}}, ["step", "t", *EGO_COLUMNS])

_SAH_AGENTS = _sah_schema("sah.AgentStates", "The agents valid at one step (box centre, global velocity)", {
    **_STEP, "ids": _INT_LIST, "states": {**_ROWS, "description": "[x, y, yaw, vx, vy] per id"},
}, ["step", "t", "ids", "states"])

_SAH_LIGHTS = _sah_schema("sah.LightStates", "Traffic light states (LightState) at one step", {
    **_STEP, "groups": _INT_LIST, "states": _INT_LIST}, ["step", "t", "groups", "states"])

_SAH_PLANNER = _sah_schema("sah.PlannerStep", "One planner call", {
    **_STEP, "mode": {"type": ["string", "null"]}, "planner_ms": {"type": "number"},
    "dt": {"type": ["number", "null"], "description": "trajectory spacing [s]"},
    "trajectory": {"type": ["array", "null"], "items": {"type": "array", "items": _FLOATISH},
                   "description": "[x, y, yaw] rows of the chosen trajectory (null when not kept)"},
    "num_proposals": _INT,
    "trace": {"type": ["object", "null"],
              "description": "what the planner did at this call (SAH-Drive: steps run, P, D, w_r, w_c, N, "
                             "counters, fusion weight; non-finite numbers as strings), null when it reports nothing"},
}, ["step", "t", "mode", "planner_ms", "trajectory"])


#: topic -> schema, in registration order.
TOPICS: dict[str, dict] = {
    T_METADATA: _SAH_METADATA, T_MAP: SCENE_UPDATE_SCHEMA, T_PATHS: SCENE_UPDATE_SCHEMA,
    T_TF: FRAME_TRANSFORM_SCHEMA, T_SCENE_EGO: SCENE_UPDATE_SCHEMA, T_SCENE_AGENTS: SCENE_UPDATE_SCHEMA,
    T_SCENE_LIGHTS: SCENE_UPDATE_SCHEMA, T_PLAN: SCENE_UPDATE_SCHEMA, T_PROPOSALS: SCENE_UPDATE_SCHEMA,
    T_EGO: _SAH_EGO, T_AGENTS: _SAH_AGENTS, T_LIGHTS: _SAH_LIGHTS, T_PLANNER: _SAH_PLANNER,
}
_SAH_TOPICS = (T_METADATA, T_EGO, T_AGENTS, T_LIGHTS, T_PLANNER, T_PROPOSALS)


# ============================================================================ helpers
def _ns(k: int, dt: float) -> int:
    return LOG_EPOCH_NS + int(round(k * dt * 1e9))


def _jsonable(v: Any) -> Any:
    """A metric value as strict JSON (numpy scalars unwrapped, non-finite floats as strings)."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return enc_float(float(v))
    if v is None or isinstance(v, str):
        return v
    return str(v)


def _unjson(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _unjson(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_unjson(x) for x in v]
    if isinstance(v, str) and v in NON_FINITE:
        return float(v)
    return v


# ============================================================================ writing
def _check_inputs(run: SimRun, info) -> None:
    calls = len(info.planner_ms)
    if calls > run.num_steps:
        raise ValueError(f"write_sim_log: {calls} planner calls for {run.num_steps} steps")
    if len(info.modes) != calls:
        raise ValueError(f"write_sim_log: {len(info.modes)} modes for {calls} planner calls")
    if info.trajectories and len(info.trajectories) != calls:
        raise ValueError(f"write_sim_log: {len(info.trajectories)} trajectories for {calls} planner calls")
    if run.light_states.ndim != 2 or len(run.light_states) != run.num_steps:
        raise ValueError(f"write_sim_log: light_states must be [T, G], got {run.light_states.shape}")


def _write_records(f: BinaryIO, scenario: Scenario, run: SimRun, info, planner: str, observation: str,
                   metrics: dict | None) -> None:
    """The whole MCAP: metadata, t = 0 messages, then every step's messages in time order."""
    dt = float(run.dt)
    T = run.num_steps
    calls = len(info.planner_ms)
    trajs = list(info.trajectories)
    frames = list(getattr(info, "frames", []) or [])
    modes = [None if m is None else str(m) for m in info.modes]
    groups = [int(g) for g in scenario.light_groups]
    if len(groups) != run.light_states.shape[1]:
        groups = list(range(run.light_states.shape[1]))
    spots = fx.light_spots(scenario) if groups else []
    col = {g: k for k, g in enumerate(groups)}
    spots = [s for s in spots if s[0] in col]
    any_proposals = any(tr.proposals is not None and np.asarray(tr.proposals).size for tr in trajs)
    ag = run.agents

    writer = Writer(f, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
    writer.start(profile="", library="sah_cli")
    writer.add_metadata(METADATA_NAME, {
        "schema_version": str(SIM_LOG_SCHEMA_VERSION), "kind": KIND, "scenario_id": str(scenario.id),
        "scenario_type": str(scenario.type), "planner": str(planner), "observation": str(observation),
        "num_steps": str(T), "digest": scenario.digest})
    channels: dict[str, int] = {}
    schema_ids: dict[str, int] = {}
    for topic, schema in TOPICS.items():
        if topic == T_SCENE_LIGHTS and not spots or topic == T_PLAN and not trajs or \
                topic == T_PROPOSALS and not any_proposals:
            continue
        name = schema["title"]
        if name not in schema_ids:
            schema_ids[name] = writer.register_schema(name, "jsonschema", dumps(schema))
        channels[topic] = writer.register_channel(topic, "json", schema_ids[name])
    seq = dict.fromkeys(channels, 0)

    def put(topic: str, ns: int, msg: dict) -> None:
        writer.add_message(channels[topic], log_time=ns, data=dumps(msg), publish_time=ns, sequence=seq[topic])
        seq[topic] += 1

    ns0 = _ns(0, dt)
    put(T_METADATA, ns0, {
        "schema_version": SIM_LOG_SCHEMA_VERSION, "kind": KIND,
        "scenario": {"id": str(scenario.id), "type": str(scenario.type), "town": str(scenario.town),
                     "seed": int(scenario.seed), "map_name": str(scenario.map.name), "digest": scenario.digest,
                     "duration_s": float(scenario.duration_s)},
        "planner": str(planner), "observation": str(observation), "dt": dt, "num_steps": T,
        "planner_calls": calls, "trajectories_kept": bool(trajs), "ended_early": bool(run.ended_early),
        "log_epoch_ns": LOG_EPOCH_NS, "ego_columns": list(EGO_COLUMNS), "light_groups": groups,
        "agents": {"ids": [int(i) for i in ag.ids], "types": [int(t) for t in ag.types],
                   "size": [[float(v) for v in row] for row in ag.size]},
        "metrics": None if metrics is None else _jsonable(metrics),
    })
    put(T_MAP, ns0, fx.map_scene(scenario, run, ns0))
    put(T_PATHS, ns0, fx.paths_scene(scenario, run, ns0))

    centres = rear_axle_to_center(run.ego, PACIFICA)
    type_names = [fx.type_name(t) for t in ag.types]
    agent_colours = [fx.rgba(fx.AGENT_HEX.get(int(t), "#6b4a36"), 0.9) for t in ag.types]
    ego_colour = fx.rgba(fx.EGO_HEX, 0.9)
    plan_colour = fx.rgba(fx.PLAN_HEX)
    last_lights = None
    for k in range(T):
        ns = _ns(k, dt)
        t = round(k * dt, 9)
        e = run.ego[k]
        put(T_TF, ns, {"timestamp": fx.stamp(ns), "parent_frame_id": MAP_FRAME, "child_frame_id": EGO_FRAME,
                       "translation": fx.vec(e[StateIdx.X], e[StateIdx.Y]),
                       "rotation": fx.quat(e[StateIdx.YAW])})
        cx, cy, cyaw = centres[k]
        put(T_SCENE_EGO, ns, fx.scene([fx.entity(
            ns, "ego", metadata=[("vx", f"{float(e[StateIdx.VX]):.2f}"), ("step", k)],
            cubes=[fx.cube(cx, cy, cyaw, PACIFICA.length, PACIFICA.width, PACIFICA.height, ego_colour)])]))
        rows = np.flatnonzero(ag.valid[:, k])
        ents = []
        for i in rows:
            s = ag.states[i, k]
            length, width, height = (float(v) for v in ag.size[i])
            ents.append(fx.entity(ns, f"agent/{int(ag.ids[i])}", metadata=[
                ("type", type_names[i]), ("speed", f"{math.hypot(s[3], s[4]):.1f}")],
                cubes=[fx.cube(s[0], s[1], s[2], length, width, max(height, 0.3), agent_colours[i])]))
        put(T_SCENE_AGENTS, ns, fx.scene(ents, delete_all_before=ns))
        lights = [int(v) for v in run.light_states[k]]
        # the light scene persists in viewers: send it when it changes, and every second as a keyframe
        if spots and (k % _LIGHT_KEYFRAME == 0 or lights != last_lights):
            spheres = [{"pose": fx.pose(x, y, 0.5), "size": fx.vec(1.0, 1.0, 1.0),
                        "color": fx.rgba(fx.LIGHT_HEX.get(lights[col[g]], "#8a8a8a"))} for g, x, y in spots]
            put(T_SCENE_LIGHTS, ns, fx.scene([fx.entity(ns, "lights", spheres=spheres)]))
            last_lights = lights
        put(T_EGO, ns, {"step": k, "t": t, **{c: enc_float(e[j]) for j, c in enumerate(EGO_COLUMNS)}})
        put(T_AGENTS, ns, {"step": k, "t": t, "ids": [int(ag.ids[i]) for i in rows],
                           "states": [[enc_float(v) for v in ag.states[i, k]] for i in rows]})
        put(T_LIGHTS, ns, {"step": k, "t": t, "groups": groups, "states": lights})
        if k < calls:
            tr = trajs[k] if trajs else None
            poses = None if tr is None else tr.states[:, :3]
            props = None if tr is None or tr.proposals is None else np.asarray(tr.proposals, dtype=np.float64)
            n_props = 0 if props is None or props.size == 0 else int(props.shape[0])
            put(T_PLANNER, ns, {
                "step": k, "t": t, "mode": modes[k], "planner_ms": float(info.planner_ms[k]),
                "dt": None if tr is None else float(tr.dt),
                "trajectory": None if poses is None else [[enc_float(v) for v in row] for row in poses],
                "num_proposals": n_props, "trace": _jsonable(frames[k]) if k < len(frames) else None})
            if poses is not None:
                put(T_PLAN, ns, fx.scene([fx.entity(ns, "plan", metadata=[("mode", modes[k] or "none")],
                                                    lines=[fx.line(poses[:, :2], plan_colour, 0.25, z=0.05)])]))
            if any_proposals:
                lines = [] if n_props == 0 else [
                    fx.line(p[:, :2], fx.rgba(fx.PROPOSAL_HEX, 0.45), 0.1, z=0.04)
                    for p in props.reshape(n_props, -1, props.shape[-1])]
                put(T_PROPOSALS, ns, fx.scene([fx.entity(ns, "proposals", metadata=[("count", n_props)],
                                                         lines=lines)]))
        f.flush()
    writer.finish()


def write_sim_log(path: Path, scenario: Scenario, run: SimRun, info, *, planner: str, observation: str,
                  metrics: dict | None = None) -> Path:
    """Write one closed-loop run as a simulation log (MCAP, JSON channels, zstd chunks), atomically.

    Args:
        path: destination (by convention ``*.mcap``); replaced if it exists, parents created.
        scenario: the scenario that was run.
        run, info: what :func:`sah_cli.sim.loop.run_scenario` returned (call it with
            ``keep_trajectories=True`` to log the trajectories and proposals); ``info`` may be
            None (no planner calls logged).
        planner, observation: names recorded in the metadata.
        metrics: optional ``{name: value}`` scores (nested dicts and lists allowed).

    Returns:
        ``path``.

    Raises:
        SahError: the file cannot be written.
        ValueError: ``info`` does not match ``run`` (more calls than steps, missing modes, ...).
    """
    path = Path(path)
    info = RunInfo() if info is None else info
    _check_inputs(run, info)
    atomic_write(path, lambda f: _write_records(f, scenario, run, info, planner, observation, metrics))
    return path


# ============================================================================ reading
@dataclass(frozen=True, eq=False)
class SimLog:
    """A simulation log read back by :func:`read_sim_log`.

    Attributes:
        path: the file.
        metadata: the ``/sah/metadata`` document (scenario, planner, observation, dt, metrics, ...)
            without the agent table.
        ego: ``[T, 11]`` simulated ego states (bit-identical to the run's).
        agents: the simulated agents (ids, types, size, states ``[N, T, 5]``, valid ``[N, T]``).
        light_groups: ``[G]``; light_states: ``[T, G]`` uint8.
        trajectories: one ``[K, 3]`` (x, y, yaw) array per planner call (empty when not kept).
        proposals: per planner call, ``[P, K', 2]`` proposal x, y (1 mm) or None.
        modes: per planner call, the planner's mode (or None).
        planner_ms: per planner call, its wall time [ms].
        frames: per planner call, the planner's trace dict (empty when the planner reports none).
    """

    path: Path
    metadata: dict
    ego: np.ndarray
    agents: AgentHistory
    light_groups: np.ndarray
    light_states: np.ndarray
    trajectories: list
    proposals: list
    modes: list
    planner_ms: list
    frames: list = ()

    @property
    def dt(self) -> float:
        return float(self.metadata["dt"])

    @property
    def num_steps(self) -> int:
        return len(self.ego)

    @property
    def ended_early(self) -> bool:
        return bool(self.metadata["ended_early"])

    def to_run(self) -> SimRun:
        """The log as a :class:`SimRun` (what the metrics score)."""
        return SimRun(ego=self.ego, agents=self.agents, light_states=self.light_states, dt=self.dt,
                      ended_early=self.ended_early)


def _read_raw(path: Path) -> RawMcap:
    return read_mcap(path, _SAH_TOPICS, metadata_name=METADATA_NAME, kind="simulation log")


def _docs(path: Path, raw: RawMcap, topic: str) -> list[tuple[int, Any]]:
    msgs = raw.messages[topic]
    if msgs and raw.encodings.get(topic) != "json":
        fail(path, f"corrupt simulation log ({topic} has encoding {raw.encodings.get(topic)!r}, expected 'json')")
    out = []
    for ns, data in msgs:
        try:
            out.append((ns, json.loads(data)))
        except ValueError as e:
            fail(path, f"corrupt {topic} message ({brief(e)})")
    return out


def _by_step(path: Path, topic: str, docs: list[tuple[int, Any]], count: int) -> list[Any]:
    """The messages of a per-step topic, ordered by step, checking steps 0..count-1 are all there."""
    try:
        docs = sorted((d for _, d in docs), key=lambda d: d["step"])
        steps = [d["step"] for d in docs]
    except (KeyError, TypeError) as e:
        fail(path, f"corrupt {topic} message ({brief(e)})")
    if steps != list(range(count)):
        fail(path, f"corrupt simulation log ({len(steps)} messages on {topic}, expected steps 0..{count - 1})")
    return docs


def _floats(row: Any, n: int | None = None) -> list[float]:
    if not isinstance(row, list):
        raise TypeError(f"expected a list of numbers, got {type(row).__name__}")
    if n is not None and len(row) != n:
        raise ValueError(f"expected {n} numbers, got {len(row)}")
    return [dec_float(v) for v in row]


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def read_sim_log(path: Path) -> SimLog:
    """Read a simulation log written by :func:`write_sim_log`.

    Raises:
        SahError: with a one-line message naming the file when it is missing, not an MCAP file,
            truncated or corrupt, not a sah simulation log (a scenario log, a foreign MCAP), of
            another schema version, or when its content cannot be decoded.
    """
    path = Path(path)
    raw = _read_raw(path)
    if raw.metadata is None:
        fail(path, f"not a sah simulation log (no '{METADATA_NAME}' metadata record)")
    version = raw.metadata.get("schema_version")
    if version != str(SIM_LOG_SCHEMA_VERSION):
        fail(path, f"simulation log schema version {version}, this sah reads {SIM_LOG_SCHEMA_VERSION}")
    meta_docs = _docs(path, raw, T_METADATA)
    if len(meta_docs) != 1:
        fail(path, f"corrupt simulation log ({len(meta_docs)} messages on {T_METADATA}, expected 1)")
    meta = meta_docs[0][1]
    topic = T_METADATA
    try:
        if meta["schema_version"] != SIM_LOG_SCHEMA_VERSION or meta["kind"] != KIND:
            raise ValueError(f"schema_version {meta['schema_version']!r} / kind {meta['kind']!r}")
        T, calls = int(meta["num_steps"]), int(meta["planner_calls"])
        table = meta["agents"]
        ids = np.array(table["ids"], dtype=np.int64).reshape(-1)
        types = np.array(table["types"], dtype=np.int64).reshape(-1)
        size = np.array([_floats(r, 3) for r in table["size"]], dtype=np.float64).reshape(-1, 3)
        groups = np.array(meta["light_groups"], dtype=np.int64).reshape(-1)
        if T < 1 or calls < 0 or calls > T or not len(ids) == len(types) == len(size):
            raise ValueError("inconsistent counts")
        row_of = {int(a): r for r, a in enumerate(ids)}

        topic = T_EGO
        ego = np.array([_floats([d[c] for c in EGO_COLUMNS], EGO_STATE_DIM)
                        for d in _by_step(path, topic, _docs(path, raw, topic), T)], dtype=np.float64)
        topic = T_AGENTS
        states = np.zeros((len(ids), T, AGENT_STATE_DIM))
        valid = np.zeros((len(ids), T), dtype=bool)
        for k, d in enumerate(_by_step(path, topic, _docs(path, raw, topic), T)):
            if len(d["ids"]) != len(d["states"]):
                raise ValueError(f"step {k}: {len(d['ids'])} ids, {len(d['states'])} states")
            for a, s in zip(d["ids"], d["states"]):
                r = row_of[a]
                states[r, k] = _floats(s, AGENT_STATE_DIM)
                valid[r, k] = True
        topic = T_LIGHTS
        lights = np.zeros((T, len(groups)), dtype=np.uint8)
        for k, d in enumerate(_by_step(path, topic, _docs(path, raw, topic), T)):
            if d["groups"] != groups.tolist() or len(d["states"]) != len(groups):
                raise ValueError(f"step {k}: light groups differ from the metadata's")
            lights[k] = np.array(d["states"], dtype=np.int64)
        topic = T_PLANNER
        planner_docs = _by_step(path, topic, _docs(path, raw, topic), calls)
        modes = []
        for d in planner_docs:
            if d["mode"] is not None and not isinstance(d["mode"], str):
                raise TypeError(f"mode must be a string or null, got {type(d['mode']).__name__}")
            modes.append(d["mode"])
        planner_ms = [dec_float(d["planner_ms"]) for d in planner_docs]
        traces = [d.get("trace") for d in planner_docs]
        if any(t is not None and not isinstance(t, dict) for t in traces):
            raise TypeError("trace must be an object or null")
        frames = [_unjson(t) for t in traces] if traces and all(t is not None for t in traces) else []
        trajectories = []
        if meta.get("trajectories_kept"):
            for d in planner_docs:
                trajectories.append(_frozen(np.array([_floats(r, 3) for r in d["trajectory"]],
                                                     dtype=np.float64).reshape(-1, 3)))
        topic = T_PROPOSALS
        proposals: list = [None] * calls
        step_of = {_ns(k, float(meta["dt"])): k for k in range(calls)}
        for ns, d in _docs(path, raw, topic):
            lines = d["entities"][0]["lines"]
            if lines:
                pts = [[[dec_float(p["x"]), dec_float(p["y"])] for p in ln["points"]] for ln in lines]
                proposals[step_of[ns]] = _frozen(np.array(pts, dtype=np.float64))
        agents = AgentHistory(ids, types, size, states, valid)
    except SahError:
        raise
    except DECODE_ERRORS as e:
        fail(path, f"corrupt {topic} message ({brief(e)})")
    metadata = {k: v for k, v in meta.items() if k != "agents"}
    metadata["metrics"] = None if metadata.get("metrics") is None else _unjson(metadata["metrics"])
    return SimLog(path=path, metadata=metadata, ego=_frozen(ego), agents=agents, light_groups=_frozen(groups),
                  light_states=_frozen(lights), trajectories=trajectories, proposals=proposals, modes=modes,
                  planner_ms=planner_ms, frames=frames)
