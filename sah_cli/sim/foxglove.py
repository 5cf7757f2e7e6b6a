"""The Foxglove side of a simulation log: the published schemas, the message builders and the
scenes sah draws of a run.

:data:`SCENE_UPDATE_SCHEMA` and :data:`FRAME_TRANSFORM_SCHEMA` are Foxglove's well-known
``foxglove.SceneUpdate`` and ``foxglove.FrameTransform`` JSON schemas. The builders make their
messages (stamps, poses, colours, line strips and lists, cube entities, scene updates) with
viewer coordinates rounded to 1 mm; :func:`map_scene`, :func:`paths_scene` and
:func:`light_spots` lay out what :mod:`sah_cli.sim.simlog` logs at t = 0 and per step. Nothing
here is read back exactly: the exact values travel on the log's ``/sah/*`` channels.
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from sah_cli.scenario.scenario import Scenario
from sah_cli.sim.types import SimRun
from sah_cli.types import AgentType, LightState

MAP_FRAME = "map"
EGO_FRAME = "ego"
MAP_MARGIN = 60.0  # [m] lanes within this distance of the paths' bounding box go to /map


# ============================================================================ schemas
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


SCENE_UPDATE_SCHEMA = _fx_scene_update()
FRAME_TRANSFORM_SCHEMA = _fx_frame_transform()


# ============================================================================ message builders
def stamp(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _mm(v: float) -> float:
    """A viewer coordinate: finite, rounded to 1 mm."""
    v = float(v)
    return round(v, 3) if math.isfinite(v) else 0.0


def vec(x: float, y: float, z: float = 0.0) -> dict:
    return {"x": _mm(x), "y": _mm(y), "z": _mm(z)}


def quat(yaw: float) -> dict:
    yaw = float(yaw) if math.isfinite(float(yaw)) else 0.0
    return {"x": 0.0, "y": 0.0, "z": round(math.sin(0.5 * yaw), 6), "w": round(math.cos(0.5 * yaw), 6)}


def pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict:
    return {"position": vec(x, y, z), "orientation": quat(yaw)}


_IDENTITY = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def rgba(hex_colour: str, a: float = 1.0) -> dict:
    h = hex_colour.lstrip("#")
    r, g, b = (round(int(h[k:k + 2], 16) / 255.0, 4) for k in (0, 2, 4))
    return {"r": r, "g": g, "b": b, "a": a}


# Viewer palette (the PNG renderer's colours; duplicated here so that writing never imports matplotlib).
AGENT_HEX = {AgentType.VEHICLE: "#f28e2b", AgentType.PEDESTRIAN: "#e0239b", AgentType.BICYCLE: "#12b5c9",
             AgentType.TRAFFIC_CONE: "#a3201f", AgentType.BARRIER: "#8c5a3c", AgentType.CZONE_SIGN: "#8c5a3c",
             AgentType.GENERIC_OBJECT: "#6b4a36"}
LIGHT_HEX = {LightState.GREEN: "#1fbf3a", LightState.YELLOW: "#ffd000", LightState.RED: "#e3261f",
             LightState.UNKNOWN: "#8a8a8a"}
EGO_HEX, EXPERT_HEX, DRIVEN_HEX, PLAN_HEX, PROPOSAL_HEX = "#1456d8", "#1456d8", "#7b1fa2", "#00897b", "#5f8f8a"


def type_name(t: int) -> str:
    try:
        return AgentType(int(t)).name.lower()
    except ValueError:
        return f"type_{int(t)}"


def line(points: np.ndarray, colour: dict, thickness: float, *, kind: int = 0, indices=(), z: float = 0.0) -> dict:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    pts = np.round(np.where(np.isfinite(pts), pts, 0.0), 3).tolist()
    z = _mm(z)
    return {"type": kind, "pose": _IDENTITY, "thickness": thickness, "scale_invariant": False,
            "points": [{"x": x, "y": y, "z": z} for x, y in pts], "color": colour, "colors": [],
            "indices": list(indices)}


def line_list(polylines: list[np.ndarray], colour: dict, thickness: float, z: float = 0.0) -> dict | None:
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
    return line(np.concatenate(pts), colour, thickness, kind=2, indices=idx, z=z)


def entity(ns: int, eid: str, *, frame: str = MAP_FRAME, metadata=(), **prims) -> dict:
    ent = {"timestamp": stamp(ns), "frame_id": frame, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
           "frame_locked": False, "metadata": [{"key": k, "value": str(v)} for k, v in metadata]}
    for name in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        ent[name] = list(prims.get(name, ()))
    return ent


def scene(entities: list[dict], delete_all_before: int | None = None) -> dict:
    deletions = [] if delete_all_before is None else [
        {"timestamp": stamp(delete_all_before), "type": 1, "id": ""}]
    return {"deletions": deletions, "entities": entities}


def cube(x: float, y: float, yaw: float, length: float, width: float, height: float, colour: dict) -> dict:
    return {"pose": pose(x, y, 0.5 * height, yaw), "size": vec(length, width, height), "color": colour}


# ============================================================================ scenes of a run
def map_scene(scenario: Scenario, run: SimRun, ns: int) -> dict:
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
        line_list([b for ln in normal for b in (ln.left_boundary, ln.right_boundary)],
                   rgba("#d8d8d8"), 0.15),
        line_list([ln.centerline for ln in normal], rgba("#ffffff", 0.45), 0.08, z=0.01),
        line_list([ln.centerline for ln in connectors], rgba("#ffffff", 0.25), 0.08, z=0.01),
        line_list(crosswalks, rgba("#f7f7f7", 0.8), 0.2, z=0.01),
    ]
    meta = [("map", rmap.name), ("lanes", len(normal)), ("connectors", len(connectors))]
    return scene([entity(ns, "map", metadata=meta, lines=[ln for ln in lines if ln is not None])])


def paths_scene(scenario: Scenario, run: SimRun, ns: int) -> dict:
    expert = scenario.ego[scenario.start_index:, :2]
    ents = [entity(ns, "expert_path", metadata=[("what", "expert (logged) rear-axle path")],
                    lines=[line(expert, rgba(EXPERT_HEX, 0.8), 0.25, z=0.02)]),
            entity(ns, "driven_path", metadata=[("what", "simulated rear-axle path")],
                    lines=[line(run.ego[:, :2], rgba(DRIVEN_HEX, 0.9), 0.3, z=0.03)])]
    gx, gy, gyaw = (float(v) for v in scenario.goal)
    if math.isfinite(gx) and math.isfinite(gy):
        ents.append(entity(ns, "goal", metadata=[("what", "goal pose")], arrows=[{
            "pose": pose(gx, gy, 0.05, gyaw), "shaft_length": 3.0, "shaft_diameter": 0.4,
            "head_length": 1.5, "head_diameter": 1.2, "color": rgba("#ffc400")}]))
    return scene(ents)


def light_spots(scenario: Scenario) -> list[tuple[int, float, float]]:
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
