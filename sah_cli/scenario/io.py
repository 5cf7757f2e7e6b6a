"""Scenario logs on disk: one MCAP file per :class:`~sah_cli.scenario.scenario.Scenario`.

File layout (all JSON channels use message encoding ``json`` and a ``jsonschema`` schema):

- a Metadata record named ``sah`` (string values): ``schema_version``, ``scenario_id``,
  ``scenario_type``, ``town``, ``seed``, ``duration_s``, ``map_name``, ``num_steps``,
  ``generator_version`` and ``digest`` (:attr:`Scenario.digest`);
- ``/map`` (schema ``sah.RoadMap``): one message with the whole :class:`RoadMap` - every lane field,
  polylines as ``[[x, y], ...]`` lists of floats, polygons as exterior and interior rings,
  roadblocks, light programs and ``left_hand``;
- ``/scenario`` (schema ``sah.Scenario``): one message with the scalars and lists of the scenario
  and every array as ``{"dtype", "shape", "data"}``, ``data`` being base64 of the raw
  little-endian bytes, so that the round trip is bit-exact (NaNs included);
- ``/ego`` (schema ``sah.EgoState``): one message per log step (``t``, ``x``, ``y``, ``yaw``,
  ``vx``) so that Foxglove and similar tools can plot the expert ego as a time series. The loader
  never reads it.

Reading never returns a partly built scenario: every failure is a one-line
:class:`~sah_cli.types.SahError` naming the file. Saving is atomic (temporary file in the same
folder, then ``os.replace``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, BinaryIO

from mcap.writer import CompressionType, Writer

from sah_cli.map.model import Lane, LightProgram, RoadMap, Roadblock
from sah_cli.scenario.codec import (DECODE_ERRORS, RawMcap, atomic_write, brief, dec_array, dec_bool,
                                    dec_float, dec_int, dec_ints, dec_opt_int, dec_polygon, dec_polyline,
                                    dec_str, dumps, enc_array, enc_float, enc_polygon, enc_polyline, fail,
                                    read_mcap)
from sah_cli.scenario.scenario import AgentTracks, Scenario
from sah_cli.types import Behavior, LaneType, StateIdx, TurnKind

__all__ = ["SCHEMA_VERSION", "load_scenario", "read_metadata", "save_scenario"]

SCHEMA_VERSION: int = 1

METADATA_NAME = "sah"
MAP_TOPIC = "/map"
SCENARIO_TOPIC = "/scenario"
EGO_TOPIC = "/ego"
_KIND = "scenario file"

_CHUNK_SIZE = 256 * 1024

_NUMBER = {"type": "number"}
_INT = {"type": "integer"}
_OPT_INT = {"type": ["integer", "null"]}
_FLOATISH = {"type": ["number", "string"], "description": "a number, or NaN / Infinity / -Infinity"}
_POLYLINE = {"type": "array", "items": {"type": "array", "items": _NUMBER, "minItems": 2}}
_POLYGON = {
    "type": "object",
    "properties": {
        "exterior": _POLYLINE,
        "interiors": {"type": "array", "items": _POLYLINE},
        "polygons": {"type": "array", "description": "parts of a MultiPolygon"},
    },
}
_ARRAY = {
    "type": "object",
    "properties": {
        "dtype": {"type": "string"},
        "shape": {"type": "array", "items": _INT},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
    "required": ["dtype", "shape", "data"],
}

_MAP_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "sah.RoadMap",
    "type": "object",
    "properties": {
        "name": {"type": "string"},
        "left_hand": {"type": "boolean"},
        "lanes": {"type": "array", "items": {"type": "object", "properties": {
            "id": _INT, "centerline": _POLYLINE, "left_boundary": _POLYLINE, "right_boundary": _POLYLINE,
            "width": _FLOATISH, "speed_limit": _FLOATISH, "roadblock": _INT, "left": _OPT_INT,
            "right": _OPT_INT, "predecessors": {"type": "array", "items": _INT},
            "successors": {"type": "array", "items": _INT}, "is_connector": {"type": "boolean"},
            "turn": _INT, "light_group": _OPT_INT, "intersection": _OPT_INT, "lane_type": _INT,
            "oncoming": _OPT_INT,
        }}},
        "roadblocks": {"type": "array", "items": {"type": "object", "properties": {
            "id": _INT, "lanes": {"type": "array", "items": _INT}, "is_connector": {"type": "boolean"},
            "intersection": _OPT_INT,
        }}},
        "intersections": {"type": "array", "items": {"type": "object", "properties": {
            "id": _INT, "polygon": _POLYGON}}},
        "crosswalks": {"type": "array", "items": _POLYGON},
        "carparks": {"type": "array", "items": _POLYGON},
        "extra_drivable": {"type": "array", "items": _POLYGON},
        "light_programs": {"type": "array", "items": {"type": "object", "properties": {
            "id": _INT, "junction": _INT,
            "phases": {"type": "array", "items": {"type": "array", "items": _INT}},
            "green_s": {"type": "array", "items": _FLOATISH}, "yellow_s": _FLOATISH,
            "all_red_s": _FLOATISH, "offset_s": _FLOATISH,
        }}},
    },
    "required": ["name", "lanes", "roadblocks"],
}

_SCENARIO_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "sah.Scenario",
    "type": "object",
    "properties": {
        "schema_version": _INT, "id": {"type": "string"}, "type": {"type": "string"},
        "town": {"type": "string"}, "seed": _INT, "duration_s": _NUMBER, "dt": _NUMBER,
        "agent_behavior": _INT, "early_stop": {"type": "boolean"},
        "route": {"type": "array", "items": _INT}, "goal_lanes": {"type": "array", "items": _INT},
        "meta_json": {"type": "string", "description": "Scenario.meta as a JSON document"},
        "arrays": {"type": "object", "additionalProperties": _ARRAY},
        "agents": {"type": "object", "properties": {
            "lanes": {"type": "array", "items": {"type": "array", "items": _INT}},
        }, "additionalProperties": _ARRAY},
    },
    "required": ["schema_version", "arrays", "agents"],
}

_EGO_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "sah.EgoState",
    "description": "Expert ego pose (rear axle) at one log step; t = 0 is the simulation start.",
    "type": "object",
    "properties": {"t": _NUMBER, "x": _NUMBER, "y": _NUMBER, "yaw": _NUMBER, "vx": _NUMBER},
    "required": ["t", "x", "y", "yaw", "vx"],
}

_SCENARIO_ARRAYS = ("ego", "light_groups", "light_states", "goal", "expert_reference", "obstacle_points")
_AGENT_ARRAYS = ("ids", "types", "size", "states", "valid", "behavior", "trigger_distance", "ped_path",
                 "cross_time")
_METADATA_TYPES: dict[str, type] = {
    "schema_version": int, "scenario_id": str, "scenario_type": str, "town": str, "seed": int,
    "duration_s": float, "map_name": str, "num_steps": int, "generator_version": str, "digest": str,
}


# ---------------------------------------------------------------------------------------------- documents
def _encode_map(m: RoadMap) -> dict:
    lanes = [{
        "id": int(ln.id), "centerline": enc_polyline(ln.centerline),
        "left_boundary": enc_polyline(ln.left_boundary), "right_boundary": enc_polyline(ln.right_boundary),
        "width": enc_float(ln.width), "speed_limit": enc_float(ln.speed_limit),
        "roadblock": int(ln.roadblock),
        "left": None if ln.left is None else int(ln.left),
        "right": None if ln.right is None else int(ln.right),
        "predecessors": [int(x) for x in ln.predecessors], "successors": [int(x) for x in ln.successors],
        "is_connector": bool(ln.is_connector), "turn": int(ln.turn),
        "light_group": None if ln.light_group is None else int(ln.light_group),
        "intersection": None if ln.intersection is None else int(ln.intersection),
        "lane_type": int(ln.lane_type),
        "oncoming": None if ln.oncoming is None else int(ln.oncoming),
    } for ln in m.lanes.values()]
    roadblocks = [{
        "id": int(rb.id), "lanes": [int(x) for x in rb.lanes], "is_connector": bool(rb.is_connector),
        "intersection": None if rb.intersection is None else int(rb.intersection),
    } for rb in m.roadblocks.values()]
    programs = [{
        "id": int(k), "junction": int(p.junction), "phases": [[int(g) for g in ph] for ph in p.phases],
        "green_s": [enc_float(g) for g in p.green_s], "yellow_s": enc_float(p.yellow_s),
        "all_red_s": enc_float(p.all_red_s), "offset_s": enc_float(p.offset_s),
    } for k, p in m.light_programs.items()]
    return {
        "name": str(m.name),
        "left_hand": bool(m.left_hand),
        "lanes": lanes,
        "roadblocks": roadblocks,
        "intersections": [{"id": int(k), "polygon": enc_polygon(p)} for k, p in m.intersections.items()],
        "crosswalks": [enc_polygon(p) for p in m.crosswalks],
        "carparks": [enc_polygon(p) for p in m.carparks],
        "extra_drivable": [enc_polygon(p) for p in m.extra_drivable],
        "light_programs": programs,
    }


def _decode_map(d: Any) -> RoadMap:
    lanes: dict[int, Lane] = {}
    for ld in d["lanes"]:
        lane = Lane(
            id=dec_int(ld["id"]), centerline=dec_polyline(ld["centerline"]),
            left_boundary=dec_polyline(ld["left_boundary"]),
            right_boundary=dec_polyline(ld["right_boundary"]),
            width=dec_float(ld["width"]), speed_limit=dec_float(ld["speed_limit"]),
            roadblock=dec_int(ld["roadblock"]), left=dec_opt_int(ld["left"]),
            right=dec_opt_int(ld["right"]), predecessors=dec_ints(ld["predecessors"]),
            successors=dec_ints(ld["successors"]), is_connector=dec_bool(ld["is_connector"]),
            turn=TurnKind(dec_int(ld["turn"])), light_group=dec_opt_int(ld["light_group"]),
            intersection=dec_opt_int(ld["intersection"]), lane_type=LaneType(dec_int(ld["lane_type"])),
            oncoming=dec_opt_int(ld["oncoming"]),
        )
        if lane.id in lanes:
            raise ValueError(f"duplicate lane id {lane.id}")
        lanes[lane.id] = lane
    roadblocks: dict[int, Roadblock] = {}
    for rd in d["roadblocks"]:
        rb = Roadblock(id=dec_int(rd["id"]), lanes=dec_ints(rd["lanes"]),
                       is_connector=dec_bool(rd["is_connector"]),
                       intersection=dec_opt_int(rd["intersection"]))
        roadblocks[rb.id] = rb
    programs: dict[int, LightProgram] = {}
    for pd in d["light_programs"]:
        programs[dec_int(pd["id"])] = LightProgram(
            junction=dec_int(pd["junction"]), phases=tuple(dec_ints(ph) for ph in pd["phases"]),
            green_s=tuple(dec_float(g) for g in pd["green_s"]), yellow_s=dec_float(pd["yellow_s"]),
            all_red_s=dec_float(pd["all_red_s"]), offset_s=dec_float(pd["offset_s"]),
        )
    return RoadMap(
        name=dec_str(d["name"]),
        lanes=lanes,
        roadblocks=roadblocks,
        intersections={dec_int(e["id"]): dec_polygon(e["polygon"]) for e in d["intersections"]},
        crosswalks=tuple(dec_polygon(p) for p in d["crosswalks"]),
        carparks=tuple(dec_polygon(p) for p in d["carparks"]),
        light_programs=programs,
        left_hand=dec_bool(d["left_hand"]),
        extra_drivable=tuple(dec_polygon(p) for p in d["extra_drivable"]),
    )


def _meta_json(meta: dict) -> str:
    """``Scenario.meta`` as JSON, serialised as the digest does, refusing what would not round-trip."""
    text = json.dumps(meta, default=str)
    again = json.dumps(json.loads(text), sort_keys=True, default=str)
    if again != json.dumps(meta, sort_keys=True, default=str):
        raise ValueError("scenario meta does not survive a JSON round trip (use string keys)")
    return text


def _encode_scenario(sc: Scenario) -> dict:
    a = sc.agents
    return {
        "schema_version": SCHEMA_VERSION,
        "id": str(sc.id), "type": str(sc.type), "town": str(sc.town), "seed": int(sc.seed),
        "duration_s": float(sc.duration_s), "dt": float(sc.dt),
        "agent_behavior": int(sc.agent_behavior), "early_stop": bool(sc.early_stop),
        "route": [int(r) for r in sc.route], "goal_lanes": [int(r) for r in sc.goal_lanes],
        "meta_json": _meta_json(sc.meta),
        "arrays": {name: enc_array(getattr(sc, name)) for name in _SCENARIO_ARRAYS},
        "agents": {"lanes": [[int(x) for x in ln] for ln in a.lanes],
                   **{name: enc_array(getattr(a, name)) for name in _AGENT_ARRAYS}},
    }


def _decode_scenario(d: Any, road_map: RoadMap) -> Scenario:
    ad = d["agents"]
    lanes = ad["lanes"]
    if not isinstance(lanes, list):
        raise TypeError("agents.lanes must be a list")
    agents = AgentTracks(lanes=tuple(dec_ints(ln) for ln in lanes),
                         **{name: dec_array(ad[name]) for name in _AGENT_ARRAYS})
    meta = json.loads(dec_str(d["meta_json"]))
    if not isinstance(meta, dict):
        raise TypeError("meta must be a JSON object")
    arrays = {name: dec_array(d["arrays"][name]) for name in _SCENARIO_ARRAYS}
    return Scenario(
        id=dec_str(d["id"]), type=dec_str(d["type"]), town=dec_str(d["town"]), seed=dec_int(d["seed"]),
        duration_s=dec_float(d["duration_s"]), map=road_map, agents=agents,
        route=dec_ints(d["route"]), goal_lanes=dec_ints(d["goal_lanes"]),
        agent_behavior=Behavior(dec_int(d["agent_behavior"])), early_stop=dec_bool(d["early_stop"]),
        dt=dec_float(d["dt"]), meta=meta, **arrays,
    )


def _metadata_record(sc: Scenario, generator_version: str) -> dict[str, str]:
    return {
        "schema_version": str(SCHEMA_VERSION), "scenario_id": str(sc.id), "scenario_type": str(sc.type),
        "town": str(sc.town), "seed": str(int(sc.seed)), "duration_s": repr(float(sc.duration_s)),
        "map_name": str(sc.map.name), "num_steps": str(sc.num_steps),
        "generator_version": str(generator_version), "digest": sc.digest,
    }


# ---------------------------------------------------------------------------------------------- writing
def _write_records(f: BinaryIO, scenario: Scenario, generator_version: str) -> None:
    """Write the whole MCAP (header, metadata, /map, /scenario, /ego, summary, footer) to ``f``."""
    map_bytes = dumps(_encode_map(scenario.map))
    scenario_bytes = dumps(_encode_scenario(scenario))
    writer = Writer(f, chunk_size=_CHUNK_SIZE, compression=CompressionType.ZSTD)
    writer.start(profile="", library="sah_cli")
    writer.add_metadata(METADATA_NAME, _metadata_record(scenario, generator_version))
    channels = {}
    topics = ((MAP_TOPIC, _MAP_SCHEMA), (SCENARIO_TOPIC, _SCENARIO_SCHEMA), (EGO_TOPIC, _EGO_SCHEMA))
    for topic, schema in topics:
        schema_id = writer.register_schema(schema["title"], "jsonschema", dumps(schema))
        channels[topic] = writer.register_channel(topic, "json", schema_id)
    writer.add_message(channels[MAP_TOPIC], log_time=0, data=map_bytes, publish_time=0)
    writer.add_message(channels[SCENARIO_TOPIC], log_time=0, data=scenario_bytes, publish_time=0)
    ego = scenario.ego
    for k in range(len(ego)):
        ns = int(round(k * scenario.dt * 1e9))
        msg = {"t": round((k - scenario.start_index) * scenario.dt, 9), "x": float(ego[k, StateIdx.X]),
               "y": float(ego[k, StateIdx.Y]), "yaw": float(ego[k, StateIdx.YAW]),
               "vx": float(ego[k, StateIdx.VX])}
        writer.add_message(channels[EGO_TOPIC], log_time=ns, data=dumps(msg), publish_time=ns, sequence=k)
    writer.finish()


def save_scenario(scenario: Scenario, path: Path, generator_version: str = "") -> None:
    """Write ``scenario`` to ``path`` as a sah scenario log (MCAP, zstd chunks), atomically.

    The file is first written to a hidden temporary file in the same folder and then moved over
    ``path`` with ``os.replace``, so a crash never leaves a half-written file under the final name.
    Missing parent folders are created.

    Args:
        scenario: the scenario to store.
        path: destination file (by convention ``*.mcap``); replaced if it exists.
        generator_version: free-form version of the generator that built the scenario, recorded in
            the ``sah`` metadata for cache checks.

    Raises:
        SahError: when the file cannot be written (permissions, full disk, ...).
    """
    path = Path(path)
    atomic_write(path, lambda f: _write_records(f, scenario, generator_version))


# ---------------------------------------------------------------------------------------------- reading
def _parse_metadata(path: Path, raw: dict[str, str] | None, check_version: bool) -> dict[str, Any]:
    if raw is None:
        fail(path, f"not a sah scenario log (no '{METADATA_NAME}' metadata record)")
    version_text = raw.get("schema_version")
    if version_text is None:
        fail(path, "not a sah scenario log (the sah metadata has no schema_version)")
    try:
        version = int(version_text)
    except ValueError:
        fail(path, f"bad schema version {version_text!r} in the sah metadata")
    if check_version and version != SCHEMA_VERSION:
        fail(path, f"schema version {version}, this sah reads {SCHEMA_VERSION}; regenerate it")
    out: dict[str, Any] = dict(raw)
    if version != SCHEMA_VERSION:
        out["schema_version"] = version
        return out
    for key, kind in _METADATA_TYPES.items():
        if key not in raw:
            fail(path, f"bad sah metadata (no '{key}')")
        try:
            out[key] = kind(raw[key])
        except ValueError:
            fail(path, f"bad sah metadata ({key}={raw[key]!r} is not a {kind.__name__})")
    return out


def read_metadata(path: Path, check_version: bool = True) -> dict[str, Any]:
    """The ``sah`` metadata record of a scenario log, without decoding the scenario.

    Values are typed: ``schema_version``, ``seed`` and ``num_steps`` are ints, ``duration_s`` a float,
    the others (``scenario_id``, ``scenario_type``, ``town``, ``map_name``, ``generator_version``,
    ``digest``) strings. Unknown keys are passed through as strings.

    Args:
        path: the ``.mcap`` file.
        check_version: raise when the schema version is not :data:`SCHEMA_VERSION` (when False, a
            record of another version is returned as is, with only ``schema_version`` typed).

    Returns:
        The metadata as a dict.

    Raises:
        SahError: the file is missing, not an MCAP file, truncated or corrupt, not a sah scenario
            log, or (with ``check_version``) of another schema version.
    """
    path = Path(path)
    raw = read_mcap(path, (), metadata_name=METADATA_NAME, kind=_KIND)
    return _parse_metadata(path, raw.metadata, check_version)


def _single_message(path: Path, raw: RawMcap, topic: str) -> Any:
    msgs = raw.messages[topic]
    if not msgs:
        fail(path, f"not a sah scenario log (no {topic} message)")
    if len(msgs) > 1:
        fail(path, f"corrupt scenario log ({len(msgs)} messages on {topic}, expected 1)")
    if raw.encodings[topic] != "json":
        fail(path, f"corrupt scenario log ({topic} has encoding {raw.encodings[topic]!r}, expected 'json')")
    try:
        return json.loads(msgs[0][1])
    except ValueError as e:  # JSONDecodeError and UnicodeDecodeError
        fail(path, f"corrupt {topic} message ({brief(e)})")


def load_scenario(path: Path) -> Scenario:
    """Read a scenario log written by :func:`save_scenario`.

    Only the metadata, ``/map`` and ``/scenario`` are read (``/ego`` is for viewers). The decoded
    scenario's digest is checked against the one recorded in the metadata.

    Args:
        path: the ``.mcap`` file.

    Returns:
        The scenario, equal to the saved one (same digest, bit-identical arrays, same map).

    Raises:
        SahError: with a one-line message naming the file when it is missing, not an MCAP file,
            truncated or corrupt, not a sah scenario log, of another schema version, or when its
            content cannot be decoded.
    """
    path = Path(path)
    raw = read_mcap(path, (MAP_TOPIC, SCENARIO_TOPIC), metadata_name=METADATA_NAME, kind=_KIND)
    metadata = _parse_metadata(path, raw.metadata, check_version=True)
    map_doc = _single_message(path, raw, MAP_TOPIC)
    scenario_doc = _single_message(path, raw, SCENARIO_TOPIC)
    try:
        version = scenario_doc["schema_version"]
    except (KeyError, TypeError):
        fail(path, f"corrupt {SCENARIO_TOPIC} message (no schema_version)")
    if version != SCHEMA_VERSION:
        fail(path, f"schema version {version}, this sah reads {SCHEMA_VERSION}; regenerate it")
    try:
        road_map = _decode_map(map_doc)
    except DECODE_ERRORS as e:
        fail(path, f"corrupt {MAP_TOPIC} message ({brief(e)})")
    try:
        scenario = _decode_scenario(scenario_doc, road_map)
        digest = scenario.digest
    except DECODE_ERRORS as e:
        fail(path, f"corrupt {SCENARIO_TOPIC} message ({brief(e)})")
    if digest != metadata["digest"]:
        fail(path, f"content digest {digest} does not match the recorded {metadata['digest']} "
                    "(file corrupt or edited); regenerate it")
    return scenario

