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
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import shapely
from mcap.writer import CompressionType, Writer

from sah_cli.geometry import box_corners, boxes_overlap
from sah_cli.scenario.codec import (DECODE_ERRORS, NON_FINITE, RawMcap, atomic_write, brief, dec_float, dumps,
                                    enc_float, fail, read_mcap)
from sah_cli.scenario.scenario import Scenario
from sah_cli.sim.loop import RunInfo
from sah_cli.sim.types import PACIFICA, AgentHistory, SimRun, rear_axle_to_center
from sah_cli.types import AGENT_STATE_DIM, EGO_STATE_DIM, AgentType, LightState, SahError, StateIdx

__all__ = [
    "SIM_LOG_SCHEMA_VERSION", "LOG_EPOCH_NS", "TOPICS", "SimLog", "SimCollision", "find_collisions",
    "read_sim_log", "render_sim_run", "write_sim_log",
]

SIM_LOG_SCHEMA_VERSION: int = 1
#: Log time of t = 0 (2023-11-14T22:13:20Z): a fixed, realistic-looking epoch for viewers.
LOG_EPOCH_NS: int = 1_700_000_000 * 1_000_000_000
METADATA_NAME = "sah_sim"
KIND = "sah.sim_log"
MAP_FRAME = "map"
EGO_FRAME = "ego"
CHUNK_SIZE = 64 * 1024  # small chunks (~2 steps): a crash loses at most this much of the stream
_LIGHT_KEYFRAME = 10  # [steps] between full light scenes
MAP_MARGIN = 60.0  # [m] lanes within this distance of the paths' bounding box go to /map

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


# ============================================================================ JSON schemas
# Foxglove's well-known schemas (https://github.com/foxglove/foxglove-sdk, schemas/jsonschema),
# built from their parts: the field names, types and required lists are Foxglove's.
def _prop(kind: str, description: str, **extra) -> dict:
    return {"type": kind, "description": description, **extra}


def _fx_time(description: str) -> dict:
    return {"type": "object", "title": "time", "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, "description": description}


def _fx_duration(description: str) -> dict:
    return {"type": "object", "title": "duration", "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}, "description": description}


def _fx_xyz(title: str, description: str, what: str) -> dict:
    return {"title": title, "description": description, "type": "object",
            "properties": {a: _prop("number", f"{a} coordinate {what}") for a in "xyz"},
            "required": ["x", "y", "z"]}


def _fx_vector3(description: str) -> dict:
    return _fx_xyz("foxglove.Vector3", description, "length")


def _fx_point3(description: str = "A position in 3D space") -> dict:
    return _fx_xyz("foxglove.Point3", description, "position")


def _fx_quaternion(description: str) -> dict:
    return {"title": "foxglove.Quaternion", "description": description, "type": "object",
            "properties": {a: _prop("number", f"{a} value") for a in "xyzw"},
            "required": ["x", "y", "z", "w"]}


def _fx_pose(description: str) -> dict:
    return {"title": "foxglove.Pose", "description": description, "type": "object",
            "properties": {"position": _fx_vector3("Position in 3D space"),
                           "orientation": _fx_quaternion("Orientation in 3D space")},
            "required": ["position", "orientation"]}


def _fx_color(description: str) -> dict:
    return {"title": "foxglove.Color", "description": description, "type": "object",
            "properties": {c: _prop("number", f"{name} value between 0 and 1")
                           for c, name in zip("rgba", ("Red", "Green", "Blue", "Alpha"))},
            "required": ["r", "g", "b", "a"]}


def _fx_list(items: dict, description: str) -> dict:
    return {"type": "array", "items": items, "description": description}


def _fx_indices() -> dict:
    return _fx_list({"type": "integer", "minimum": 0}, "Indices into the points (and colors) arrays")


def _fx_primitive(title: str, description: str, props: dict, required: list[str]) -> dict:
    return {"title": title, "description": description, "type": "object", "properties": props,
            "required": required}


def _fx_scene_entity() -> dict:
    arrow = _fx_primitive("foxglove.ArrowPrimitive", "An arrow", {
        "pose": _fx_pose("Tail position and orientation (identity points along +x)"),
        "shaft_length": _prop("number", "Shaft length"), "shaft_diameter": _prop("number", "Shaft diameter"),
        "head_length": _prop("number", "Head length"), "head_diameter": _prop("number", "Head diameter"),
        "color": _fx_color("Color of the arrow"),
    }, ["pose", "shaft_length", "shaft_diameter", "head_length", "head_diameter", "color"])
    cube = _fx_primitive("foxglove.CubePrimitive", "A cube or rectangular prism", {
        "pose": _fx_pose("Centre and orientation of the cube"), "size": _fx_vector3("Size along each axis"),
        "color": _fx_color("Color of the cube"),
    }, ["pose", "size", "color"])
    sphere = _fx_primitive("foxglove.SpherePrimitive", "A sphere or ellipsoid", {
        "pose": _fx_pose("Centre and orientation of the sphere"),
        "size": _fx_vector3("Diameter along each axis"), "color": _fx_color("Color of the sphere"),
    }, ["pose", "size", "color"])
    cylinder = _fx_primitive("foxglove.CylinderPrimitive", "A cylinder or truncated cone", {
        "pose": _fx_pose("Centre and orientation of the cylinder (flat faces normal to z)"),
        "size": _fx_vector3("Size of the bounding box"),
        "bottom_scale": _prop("number", "Bottom face diameter / bounding box (0-1)"),
        "top_scale": _prop("number", "Top face diameter / bounding box (0-1)"),
        "color": _fx_color("Color of the cylinder"),
    }, ["pose", "size", "bottom_scale", "top_scale", "color"])
    line_type = {"title": "foxglove.LineType", "description": "How the points are joined", "oneOf": [
        {"title": "LINE_STRIP", "const": 0, "description": "0-1, 1-2, ..., (n-1)-n"},
        {"title": "LINE_LOOP", "const": 1, "description": "0-1, 1-2, ..., (n-1)-n, n-0"},
        {"title": "LINE_LIST", "const": 2, "description": "0-1, 2-3, 4-5, ..."}]}
    line = _fx_primitive("foxglove.LinePrimitive", "Points joined by lines", {
        "type": line_type, "pose": _fx_pose("Origin of the points in the entity's frame"),
        "thickness": _prop("number", "Line thickness"),
        "scale_invariant": _prop("boolean", "thickness in screen pixels (true) or metres (false)"),
        "points": _fx_list(_fx_point3(), "Points along the line"),
        "color": _fx_color("Color of the whole line (unless colors is non-empty)"),
        "colors": _fx_list(_fx_color("Per-point color"), "Per-point colors (empty or one per point)"),
        "indices": _fx_indices(),
    }, ["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"])
    triangles = _fx_primitive("foxglove.TriangleListPrimitive", "A list of triangles", {
        "pose": _fx_pose("Origin of the triangles"), "points": _fx_list(_fx_point3(), "Vertices, in triples"),
        "color": _fx_color("Color of the whole shape (unless colors is non-empty)"),
        "colors": _fx_list(_fx_color("Per-vertex color"), "Per-vertex colors"), "indices": _fx_indices(),
    }, ["pose", "points", "color", "colors", "indices"])
    text = _fx_primitive("foxglove.TextPrimitive", "A text label", {
        "pose": _fx_pose("Centre of the text box and orientation of the text"),
        "billboard": _prop("boolean", "Always face the camera"), "font_size": _prop("number", "Font size"),
        "scale_invariant": _prop("boolean", "font_size in screen pixels (true) or metres (false)"),
        "color": _fx_color("Color of the text"), "text": _prop("string", "Text"),
    }, ["pose", "billboard", "font_size", "scale_invariant", "color", "text"])
    model = _fx_primitive("foxglove.ModelPrimitive", "A 3D model from a URL or embedded data", {
        "pose": _fx_pose("Origin of the model"), "scale": _fx_vector3("Scale along each axis"),
        "color": _fx_color("Color used when override_color is true"),
        "override_color": _prop("boolean", "Use color instead of the model's materials"),
        "url": _prop("string", "URL of the model file"), "media_type": _prop("string", "Media type of data"),
        "data": _prop("string", "Embedded model", contentEncoding="base64"),
    }, ["pose", "scale", "color", "override_color", "url", "media_type", "data"])
    key_value = _fx_primitive("foxglove.KeyValuePair", "A key with its value", {
        "key": _prop("string", "Key"), "value": _prop("string", "Value")}, ["key", "value"])
    return {
        "title": "foxglove.SceneEntity",
        "description": "A visual element of a 3D scene, made of primitives sharing one frame",
        "type": "object",
        "properties": {
            "timestamp": _fx_time("Timestamp of the entity"),
            "frame_id": _prop("string", "Frame of reference"),
            "id": _prop("string", "Identifier; replaces any earlier entity with this id on the topic"),
            "lifetime": _fx_duration("Time after timestamp when the entity is removed (zero: never)"),
            "frame_locked": _prop("boolean", "Follow frame_id as it moves (true) or stay fixed (false)"),
            "metadata": _fx_list(key_value, "Additional metadata (unique keys)"),
            "arrows": _fx_list(arrow, "Arrow primitives"),
            "cubes": _fx_list(cube, "Cube primitives"),
            "spheres": _fx_list(sphere, "Sphere primitives"),
            "cylinders": _fx_list(cylinder, "Cylinder primitives"),
            "lines": _fx_list(line, "Line primitives"),
            "triangles": _fx_list(triangles, "Triangle list primitives"),
            "texts": _fx_list(text, "Text primitives"),
            "models": _fx_list(model, "Model primitives"),
        },
        "required": ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows", "cubes",
                     "spheres", "cylinders", "lines", "triangles", "texts", "models"],
    }


def _fx_scene_update() -> dict:
    deletion_type = {"title": "foxglove.SceneEntityDeletionType", "description": "What to delete", "oneOf": [
        {"title": "MATCHING_ID", "const": 0, "description": "The entity with the given id"},
        {"title": "ALL", "const": 1, "description": "Every entity of the topic"}]}
    deletion = _fx_primitive("foxglove.SceneEntityDeletion", "Removes entities published earlier", {
        "timestamp": _fx_time("Only entities older than this are deleted"),
        "type": deletion_type,
        "id": _prop("string", "Id to match when type is MATCHING_ID"),
    }, ["timestamp", "type", "id"])
    return {
        "title": "foxglove.SceneUpdate",
        "description": "An update to the entities of a 3D scene",
        "type": "object",
        "properties": {"deletions": _fx_list(deletion, "Entities to delete"),
                       "entities": _fx_list(_fx_scene_entity(), "Entities to add or replace")},
        "required": ["deletions", "entities"],
    }


def _fx_frame_transform() -> dict:
    return {
        "title": "foxglove.FrameTransform",
        "description": "Pose of a child frame in a parent frame",
        "type": "object",
        "properties": {
            "timestamp": _fx_time("Timestamp of the transform"),
            "parent_frame_id": _prop("string", "Parent frame"),
            "child_frame_id": _prop("string", "Child frame"),
            "translation": _fx_vector3("Position of the child origin in the parent frame"),
            "rotation": _fx_quaternion("Orientation of the child frame in the parent frame"),
        },
        "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
    }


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

SCENE_UPDATE_SCHEMA = _fx_scene_update()
FRAME_TRANSFORM_SCHEMA = _fx_frame_transform()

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


def _stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _mm(v: float) -> float:
    """A viewer coordinate: finite, rounded to 1 mm."""
    v = float(v)
    return round(v, 3) if math.isfinite(v) else 0.0


def _vec(x: float, y: float, z: float = 0.0) -> dict:
    return {"x": _mm(x), "y": _mm(y), "z": _mm(z)}


def _quat(yaw: float) -> dict:
    yaw = float(yaw) if math.isfinite(float(yaw)) else 0.0
    return {"x": 0.0, "y": 0.0, "z": round(math.sin(0.5 * yaw), 6), "w": round(math.cos(0.5 * yaw), 6)}


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict:
    return {"position": _vec(x, y, z), "orientation": _quat(yaw)}


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _rgba(hex_colour: str, a: float = 1.0) -> dict:
    h = hex_colour.lstrip("#")
    r, g, b = (round(int(h[k:k + 2], 16) / 255.0, 4) for k in (0, 2, 4))
    return {"r": r, "g": g, "b": b, "a": a}


# Viewer palette (the PNG renderer's colours; duplicated here so that writing never imports matplotlib).
_AGENT_HEX = {AgentType.VEHICLE: "#f28e2b", AgentType.PEDESTRIAN: "#e0239b", AgentType.BICYCLE: "#12b5c9",
              AgentType.TRAFFIC_CONE: "#a3201f", AgentType.BARRIER: "#8c5a3c", AgentType.CZONE_SIGN: "#8c5a3c",
              AgentType.GENERIC_OBJECT: "#6b4a36"}
_LIGHT_HEX = {LightState.GREEN: "#1fbf3a", LightState.YELLOW: "#ffd000", LightState.RED: "#e3261f",
              LightState.UNKNOWN: "#8a8a8a"}
_EGO_HEX, _EXPERT_HEX, _DRIVEN_HEX, _PLAN_HEX, _PROPOSAL_HEX = "#1456d8", "#1456d8", "#7b1fa2", "#00897b", "#5f8f8a"


def _type_name(t: int) -> str:
    try:
        return AgentType(int(t)).name.lower()
    except ValueError:
        return f"type_{int(t)}"


def _line(points: np.ndarray, colour: dict, thickness: float, *, kind: int = 0, indices=(), z: float = 0.0) -> dict:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    pts = np.round(np.where(np.isfinite(pts), pts, 0.0), 3).tolist()
    z = _mm(z)
    return {"type": kind, "pose": _IDENTITY, "thickness": thickness, "scale_invariant": False,
            "points": [{"x": x, "y": y, "z": z} for x, y in pts], "color": colour, "colors": [],
            "indices": list(indices)}


def _line_list(polylines: list[np.ndarray], colour: dict, thickness: float, z: float = 0.0) -> dict | None:
    """Many polylines as one LINE_LIST primitive (points once, segments by indices)."""
    pts, idx, base = [], [], 0
    for pl in polylines:
        pl = np.asarray(pl, dtype=np.float64).reshape(-1, 2)
        if len(pl) < 2:
            continue
        pts.append(pl)
        seg = np.arange(base, base + len(pl) - 1)
        idx.extend(np.stack([seg, seg + 1], 1).reshape(-1).tolist())
        base += len(pl)
    if not pts:
        return None
    return _line(np.concatenate(pts), colour, thickness, kind=2, indices=idx, z=z)


def _entity(ns: int, eid: str, *, frame: str = MAP_FRAME, metadata=(), **prims) -> dict:
    ent = {"timestamp": _stamp(ns), "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": [{"key": k, "value": str(v)} for k, v in metadata]}
    for name in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        ent[name] = list(prims.get(name, ()))
    return ent


def _scene(entities: list[dict], delete_all_before: int | None = None) -> dict:
    deletions = [] if delete_all_before is None else [
        {"timestamp": _stamp(delete_all_before), "type": 1, "id": ""}]
    return {"deletions": deletions, "entities": entities}


def _cube(x: float, y: float, yaw: float, length: float, width: float, height: float, colour: dict) -> dict:
    return {"pose": _pose(x, y, 0.5 * height, yaw), "size": _vec(length, width, height), "color": colour}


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
def _map_scene(scenario: Scenario, run: SimRun, ns: int) -> dict:
    rmap = scenario.map
    xy = np.concatenate([run.ego[:, :2], scenario.ego[scenario.start_index:, :2]])
    xy = xy[np.isfinite(xy).all(1)]
    lo, hi = xy.min(0) - MAP_MARGIN, xy.max(0) + MAP_MARGIN
    lanes = [rmap.lanes[i] for i in rmap.lanes_in_box(lo[0], lo[1], hi[0], hi[1])]
    normal = [ln for ln in lanes if not ln.is_connector]
    connectors = [ln for ln in lanes if ln.is_connector]
    box = shapely.box(lo[0], lo[1], hi[0], hi[1])
    crosswalks = [np.asarray(p.exterior.coords)[:, :2] for p in rmap.crosswalks
                  if p.geom_type == "Polygon" and p.intersects(box)]
    lines = [
        _line_list([b for ln in normal for b in (ln.left_boundary, ln.right_boundary)],
                   _rgba("#d8d8d8"), 0.15),
        _line_list([ln.centerline for ln in normal], _rgba("#ffffff", 0.45), 0.08, z=0.01),
        _line_list([ln.centerline for ln in connectors], _rgba("#ffffff", 0.25), 0.08, z=0.01),
        _line_list(crosswalks, _rgba("#f7f7f7", 0.8), 0.2, z=0.01),
    ]
    meta = [("map", rmap.name), ("lanes", len(normal)), ("connectors", len(connectors))]
    return _scene([_entity(ns, "map", metadata=meta, lines=[ln for ln in lines if ln is not None])])


def _paths_scene(scenario: Scenario, run: SimRun, ns: int) -> dict:
    expert = scenario.ego[scenario.start_index:, :2]
    ents = [_entity(ns, "expert_path", metadata=[("what", "expert (logged) rear-axle path")],
                    lines=[_line(expert, _rgba(_EXPERT_HEX, 0.8), 0.25, z=0.02)]),
            _entity(ns, "driven_path", metadata=[("what", "simulated rear-axle path")],
                    lines=[_line(run.ego[:, :2], _rgba(_DRIVEN_HEX, 0.9), 0.3, z=0.03)])]
    gx, gy, gyaw = (float(v) for v in scenario.goal)
    if math.isfinite(gx) and math.isfinite(gy):
        ents.append(_entity(ns, "goal", metadata=[("what", "goal pose")], arrows=[{
            "pose": _pose(gx, gy, 0.05, gyaw), "shaft_length": 3.0, "shaft_diameter": 0.4,
            "head_length": 1.5, "head_diameter": 1.2, "color": _rgba("#ffc400")}]))
    return _scene(ents)


def _light_spots(scenario: Scenario) -> list[tuple[int, float, float]]:
    """(light group, x, y) of the start of every signalled connector (one per group and start)."""
    seen, out = set(), []
    for lid in sorted(scenario.map.lanes):
        ln = scenario.map.lanes[lid]
        if ln.light_group is None:
            continue
        x, y = (float(v) for v in ln.centerline[0])
        key = (int(ln.light_group), round(x, 1), round(y, 1))
        if key not in seen:
            seen.add(key)
            out.append((int(ln.light_group), x, y))
    return out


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
    spots = _light_spots(scenario) if groups else []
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
    put(T_MAP, ns0, _map_scene(scenario, run, ns0))
    put(T_PATHS, ns0, _paths_scene(scenario, run, ns0))

    centres = rear_axle_to_center(run.ego, PACIFICA)
    type_names = [_type_name(t) for t in ag.types]
    agent_colours = [_rgba(_AGENT_HEX.get(int(t), "#6b4a36"), 0.9) for t in ag.types]
    ego_colour = _rgba(_EGO_HEX, 0.9)
    plan_colour = _rgba(_PLAN_HEX)
    last_lights = None
    for k in range(T):
        ns = _ns(k, dt)
        t = round(k * dt, 9)
        e = run.ego[k]
        put(T_TF, ns, {"timestamp": _stamp(ns), "parent_frame_id": MAP_FRAME, "child_frame_id": EGO_FRAME,
                       "translation": _vec(e[StateIdx.X], e[StateIdx.Y]), "rotation": _quat(e[StateIdx.YAW])})
        cx, cy, cyaw = centres[k]
        put(T_SCENE_EGO, ns, _scene([_entity(
            ns, "ego", metadata=[("vx", f"{float(e[StateIdx.VX]):.2f}"), ("step", k)],
            cubes=[_cube(cx, cy, cyaw, PACIFICA.length, PACIFICA.width, PACIFICA.height, ego_colour)])]))
        rows = np.flatnonzero(ag.valid[:, k])
        ents = []
        for i in rows:
            s = ag.states[i, k]
            length, width, height = (float(v) for v in ag.size[i])
            ents.append(_entity(ns, f"agent/{int(ag.ids[i])}", metadata=[
                ("type", type_names[i]), ("speed", f"{math.hypot(s[3], s[4]):.1f}")],
                cubes=[_cube(s[0], s[1], s[2], length, width, max(height, 0.3), agent_colours[i])]))
        put(T_SCENE_AGENTS, ns, _scene(ents, delete_all_before=ns))
        lights = [int(v) for v in run.light_states[k]]
        # the light scene persists in viewers: send it when it changes, and every second as a keyframe
        if spots and (k % _LIGHT_KEYFRAME == 0 or lights != last_lights):
            spheres = [{"pose": _pose(x, y, 0.5), "size": _vec(1.0, 1.0, 1.0),
                        "color": _rgba(_LIGHT_HEX.get(lights[col[g]], "#8a8a8a"))} for g, x, y in spots]
            put(T_SCENE_LIGHTS, ns, _scene([_entity(ns, "lights", spheres=spheres)]))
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
                put(T_PLAN, ns, _scene([_entity(ns, "plan", metadata=[("mode", modes[k] or "none")],
                                                lines=[_line(poses[:, :2], plan_colour, 0.25, z=0.05)])]))
            if any_proposals:
                lines = [] if n_props == 0 else [
                    _line(p[:, :2], _rgba(_PROPOSAL_HEX, 0.45), 0.1, z=0.04)
                    for p in props.reshape(n_props, -1, props.shape[-1])]
                put(T_PROPOSALS, ns, _scene([_entity(ns, "proposals", metadata=[("count", n_props)],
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


# ============================================================================ collisions and render
@dataclass(frozen=True)
class SimCollision:
    """The start of a contact between the ego box and an agent box.

    Attributes:
        step: simulation step of the first overlap.
        agent_id, agent_type: the other party.
        xy: ``[2]`` centroid of the overlap of the two boxes.
        at_fault: looks like the ego's fault (a rough reading of nuPlan's rule, for choosing
            what to draw, not a metric): the ego moves and hits the agent with its front half,
            or hits an agent that stands still.
    """

    step: int
    agent_id: int
    agent_type: int
    xy: tuple[float, float]
    at_fault: bool


_MOVING = 0.05  # [m/s]
COLLISION_RADIUS = 35.0  # [m] half-width of the close-up of a collision


def find_collisions(run: SimRun | SimLog) -> list[SimCollision]:
    """Every contact between the simulated ego and the simulated agents, in step order."""
    ego_c = rear_axle_to_center(run.ego, PACIFICA)
    ego_box = box_corners(ego_c[:, 0], ego_c[:, 1], ego_c[:, 2], PACIFICA.length, PACIFICA.width)  # [T, 4, 2]
    ag = run.agents
    if len(ag.ids) == 0:
        return []
    st = ag.states
    boxes = box_corners(st[..., 0], st[..., 1], st[..., 2], ag.size[:, 0, None], ag.size[:, 1, None])  # [N,T,4,2]
    finite = np.isfinite(boxes).all((-1, -2)) & np.isfinite(ego_box).all((-1, -2))[None, :]
    hit = boxes_overlap(np.where(finite[..., None, None], boxes, 0.0), ego_box[None]) & ag.valid & finite
    start = hit & ~np.concatenate([np.zeros((len(ag.ids), 1), bool), hit[:, :-1]], axis=1)
    out = []
    for i, k in sorted(zip(*np.nonzero(start)), key=lambda ik: (ik[1], ik[0])):
        inter = shapely.Polygon(ego_box[k]).intersection(shapely.Polygon(boxes[i, k]))
        c = inter.centroid if not inter.is_empty else shapely.Point(*st[i, k, :2])
        xy = (float(c.x), float(c.y))
        yaw = ego_c[k, 2]
        lon = (xy[0] - ego_c[k, 0]) * math.cos(yaw) + (xy[1] - ego_c[k, 1]) * math.sin(yaw)
        ego_moving = abs(float(run.ego[k, StateIdx.VX])) > _MOVING
        agent_still = math.hypot(st[i, k, 3], st[i, k, 4]) <= _MOVING
        out.append(SimCollision(int(k), int(ag.ids[i]), int(ag.types[i]), xy,
                                bool(ego_moving and (lon > 0.0 or agent_still))))
    return out


def render_sim_run(scenario: Scenario, run_or_log, path: Path, *, step: int | None = None,
                   trajectory=None, title: str | None = None, radius: float | None = None) -> Path:
    """Write a bird's-eye PNG of a simulated run over its scenario.

    Draws the driven path over the expert's, the simulated agents, the ego box at ``step`` and
    the expert's box at the same time, the planned trajectory and proposals at ``step`` (when
    known) and a red circle where the ego box first overlaps each agent box.

    Args:
        scenario: the scenario that was run.
        run_or_log: a :class:`SimRun`, a ``(SimRun, RunInfo)`` pair as ``run_scenario`` returns
            it (the trajectories are used when kept), or a :class:`SimLog`.
        path: output PNG path.
        step: simulation step to draw (0 = t = 0). Default: the first collision that looks
            at fault, else the last step.
        trajectory: ``[K, 2+]`` poses to draw as the plan at ``step``; default: the planner's
            trajectory at ``step`` (at the last step: the last call's) when the run carries it,
            with its proposals; ``False``: none.
        title: figure title (default: scenario id, planner, the step's reason).
        radius: half-width of the view [m] (default: a 35 m close-up centred on the contact when
            ``step`` is a collision's first step, else fits the driven and expert paths).

    Returns:
        ``path``.

    Raises:
        SahError: ``step`` out of range, or the run does not belong to the scenario.
    """
    from sah_cli.scenario.birdseye import render_scenario

    info = None
    if isinstance(run_or_log, tuple):
        run_or_log, info = run_or_log
    if isinstance(run_or_log, SimLog):
        log = run_or_log
        digest = log.metadata.get("scenario", {}).get("digest")
        if digest != scenario.digest:
            raise SahError(f"render_sim_run: {log.path} is a run of scenario "
                           f"{log.metadata.get('scenario', {}).get('id')} (digest {digest}), not of {scenario.id}")
        run = log.to_run()
        trajs, props = log.trajectories, log.proposals
        planner_name = str(log.metadata.get("planner", ""))
    elif isinstance(run_or_log, SimRun):
        run = run_or_log
        kept = list(info.trajectories) if info is not None else []
        trajs = [tr.states[:, :3] for tr in kept]
        props = [None if tr.proposals is None else np.asarray(tr.proposals) for tr in kept]
        planner_name = ""
    else:
        raise SahError(f"render_sim_run: expected a SimRun or a SimLog, got {type(run_or_log).__name__}")
    T = run.num_steps
    if T + scenario.start_index > scenario.num_steps:
        raise SahError(f"render_sim_run: the run has {T} steps, scenario {scenario.id} only "
                       f"{scenario.num_steps - scenario.start_index}")
    collisions = find_collisions(run)
    reason = ""
    if step is None:
        fault = [c for c in collisions if c.at_fault]
        step = fault[0].step if fault else T - 1
        reason = "first at-fault-looking collision" if fault else "last step"
    if isinstance(step, bool) or not isinstance(step, int | np.integer) or not 0 <= int(step) < T:
        raise SahError(f"render_sim_run: step {step!r} is out of range [0, {T - 1}]")
    step = int(step)

    plan, proposals = None, None
    if trajectory is None:
        if trajs:  # the plan in force at the step (the last call's at the final step)
            call = min(step, len(trajs) - 1)
            plan = trajs[call]
            proposals = props[call] if call < len(props) else None
    elif trajectory is not False:
        plan = np.asarray(trajectory, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[1] < 2:
            raise SahError(f"render_sim_run: trajectory must be a [K, 2+] array, got shape {plan.shape}")

    at_step = [c for c in collisions if c.step == step]
    if at_step:  # a close-up of the contact
        centre = np.asarray(at_step[0].xy)
        radius = COLLISION_RADIUS if radius is None else radius
    else:  # the whole run
        xy = np.concatenate([run.ego[:, :2], scenario.ego[scenario.start_index:, :2]])
        xy = xy[np.isfinite(xy).all(1)]
        lo, hi = xy.min(0), xy.max(0)
        centre = 0.5 * (lo + hi)
        if radius is None:
            radius = float(np.clip(0.5 * (hi - lo).max() + 25.0, 45.0, 150.0))
    if title is None:
        what = f"{planner_name}  ·  " if planner_name else ""
        n_hit = len(collisions)
        title = (f"{scenario.id}  ·  {what}t = {step * run.dt:.1f} s"
                 f"{' (' + reason + ')' if reason else ''}  ·  {n_hit} collision{'s' if n_hit != 1 else ''}")
    coll_xy = np.array([c.xy for c in collisions], dtype=np.float64).reshape(-1, 2)
    return render_scenario(scenario, Path(path), step=scenario.start_index + step, driven=run.ego,
                           collisions=coll_xy, title=title, radius=radius, sim_agents=run.agents,
                           sim_step=step, plan=plan, proposals=proposals, center=centre)
