"""Argoverse 2 HD-map adapter: a sensor log's ``log_map_archive_*.json`` becomes a :class:`RoadMap`.

The archive (Argoverse 2 "local" vector map, cropped to one log) has three top-level tables:

- ``lane_segments``: each with ``id``, ``is_intersection``, ``lane_type`` (VEHICLE / BUS / BIKE),
  ``left_lane_boundary`` / ``right_lane_boundary`` (lists of ``{x, y, z}``), ``left_neighbor_id``,
  ``right_neighbor_id``, ``successors``, ``predecessors`` (and lane-mark types, unused here);
- ``drivable_areas``: ``area_boundary`` polygons;
- ``pedestrian_crossings``: two edges ``edge1`` / ``edge2`` of a crossing.

How the project's map model is filled (every choice is listed in docs/fidelity.md):

- **Centerlines** are not stored in sensor-log maps: both boundaries are resampled at the same
  arc-length fractions and averaged, then the result is resampled every 0.5 m. The width is the
  median distance between the paired boundary points.
- **Speed limits**: the maps have none. Every lane gets the caller's default, or the per-city
  value of :data:`AV2_CITY_SPEED_LIMITS`; :func:`map_speed_limit` reads it back.
- **Neighbours** are kept only between lanes of the same direction and of compatible types
  (vehicle/bus with vehicle/bus, bike with bike); missing reciprocal links are filled in.
- **Successors/predecessors** pointing outside the crop are dropped; the two lists are made
  mutually consistent.
- **Connectors** are the ``is_intersection`` lanes. Connectors that overlap or are linked belong to
  one intersection (polygon = union of their lane polygons). The turn kind comes from the heading
  change between the start and the end of the centerline.
- **Roadblocks** group lanes linked as left/right neighbours; connectors that join the same
  incoming roadblock to the same outgoing roadblock are grouped as well (as nuPlan's roadblock
  connectors). Lanes are ordered from the left of travel to the right.
- **Drivable areas** become ``extra_drivable`` polygons, **pedestrian crossings** ``crosswalks``
  (the convex hull of their two edges). There are no traffic lights in these maps.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import MultiPoint, Polygon
from shapely.strtree import STRtree

from sah_cli.geometry import Array, arc_length, polyline_headings, project_points, resample_polyline, wrap_angle
from sah_cli.map.model import Lane, RoadMap, Roadblock
from sah_cli.types import LaneType, SahError, TurnKind

MPH = 0.44704  # [m/s] per mile per hour

#: Argoverse 2 city codes (as in the map file names) -> the town names used in scenarios.
AV2_CITY_NAMES: dict[str, str] = {
    "ATX": "austin",
    "DTW": "detroit",
    "MIA": "miami",
    "PAO": "palo_alto",
    "PIT": "pittsburgh",
    "WDC": "washington_dc",
}

#: Default speed limit [m/s] per Argoverse 2 city, used because the maps carry no limits. These are
#: the usual statutory limits of city streets there (not read from any map): 25 mph in Pittsburgh,
#: Detroit, Austin and Palo Alto, 30 mph in Miami, 20 mph in Washington DC. Override them with the
#: ``default_speed_limit`` argument (one value, or a mapping of city code -> value).
AV2_CITY_SPEED_LIMITS: dict[str, float] = {
    "ATX": 25 * MPH,
    "DTW": 25 * MPH,
    "MIA": 30 * MPH,
    "PAO": 25 * MPH,
    "PIT": 25 * MPH,
    "WDC": 20 * MPH,
}
#: Used for a city code that is not in :data:`AV2_CITY_SPEED_LIMITS` (25 mph).
FALLBACK_SPEED_LIMIT = 25 * MPH

CENTERLINE_SPACING = 0.5  # [m]
STRAIGHT_MAX_TURN = math.radians(30.0)  # |heading change| below this: straight connector
UTURN_MIN_TURN = math.radians(150.0)  # above this: U-turn
_LANE_TYPES = {"VEHICLE": LaneType.VEHICLE, "BUS": LaneType.BUS, "BIKE": LaneType.BIKE}
_MAP_NAME_RE = re.compile(r"^log_map_archive_(?P<log>.+?)_+(?P<city>[A-Z]{3})_city_(?P<n>\d+)\.json$")
SpeedLimitSpec = float | int | Mapping[str, float] | None


# ---------------------------------------------------------------------------- files and cities
def find_map_file(log_dir: Path) -> Path:
    """The ``map/log_map_archive_*.json`` of a log folder.

    Raises:
        SahError: when there is none (or several).
    """
    map_dir = Path(log_dir) / "map"
    found = sorted(map_dir.glob("log_map_archive_*.json")) if map_dir.is_dir() else []
    if not found:
        raise SahError(f"{map_dir}/log_map_archive_*.json: missing file (no Argoverse 2 map in the log folder)")
    if len(found) > 1:
        raise SahError(f"{map_dir}: {len(found)} log_map_archive_*.json files, expected one")
    return found[0]


def city_code(map_path: Path) -> str:
    """The city code (``PIT`` ...) in a map file name, ``UNK`` when the name has none."""
    m = _MAP_NAME_RE.match(Path(map_path).name)
    return m.group("city") if m else "UNK"


def city_name(code: str) -> str:
    """Town name of a city code (``PIT`` -> ``pittsburgh``); unknown codes are lower-cased."""
    return AV2_CITY_NAMES.get(code, code.lower())


def resolve_speed_limit(code: str, spec: SpeedLimitSpec = None) -> float:
    """The default speed limit [m/s] for city ``code``.

    ``spec`` is a number (used as is), a mapping city code -> value (missing cities fall back to
    the table), or None (the table, :data:`AV2_CITY_SPEED_LIMITS`).

    Raises:
        SahError: when the value is not a positive finite number.
    """
    if spec is None:
        value = AV2_CITY_SPEED_LIMITS.get(code, FALLBACK_SPEED_LIMIT)
    elif isinstance(spec, Mapping):
        value = spec.get(code, AV2_CITY_SPEED_LIMITS.get(code, FALLBACK_SPEED_LIMIT))
    else:
        value = spec
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise SahError(f"default speed limit for {code} must be a number, got {value!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise SahError(f"default speed limit for {code} must be positive, got {value}")
    return value


def map_speed_limit(road_map: RoadMap) -> float:
    """The speed limit the adapter gave every lane (Argoverse maps have none; nan for an empty map)."""
    limits = {float(ln.speed_limit) for ln in road_map.lanes.values()}
    return limits.pop() if len(limits) == 1 else float("nan")


# ---------------------------------------------------------------------------- parsing helpers
def _points(seq, what: str) -> Array:
    """``[P, 2]`` x, y of a list of ``{x, y, z}`` dicts, consecutive duplicates dropped."""
    if not isinstance(seq, list) or not seq:
        raise ValueError(f"{what} must be a non-empty list of points")
    try:
        xy = np.array([[float(p["x"]), float(p["y"])] for p in seq], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{what} has a point without numeric x/y") from None
    if not np.isfinite(xy).all():
        raise ValueError(f"{what} has non-finite coordinates")
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
    return xy[keep]


def _opt_id(value) -> int | None:
    if value is None:
        return None
    return int(value)


def _resample_fractions(xy: Array, u: Array) -> Array:
    s = arc_length(xy)
    q = u * s[-1]
    return np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], -1)


def lane_geometry(left: Array, right: Array) -> tuple[Array, Array, Array, float]:
    """(centerline, left, right, width) from two boundaries in the direction of travel.

    Both boundaries are resampled at the same arc-length fractions (about every 0.5 m of the longer
    one) and averaged; the centerline is then resampled every 0.5 m.
    """
    longest = max(float(arc_length(left)[-1]), float(arc_length(right)[-1]))
    n = max(2, int(math.ceil(longest / CENTERLINE_SPACING)) + 1)
    u = np.linspace(0.0, 1.0, n)
    lr, rr = _resample_fractions(left, u), _resample_fractions(right, u)
    centre = 0.5 * (lr + rr)
    if arc_length(centre)[-1] > 1e-3:
        centre = resample_polyline(centre, CENTERLINE_SPACING)
    width = float(np.median(np.linalg.norm(lr - rr, axis=1)))
    return centre, lr, rr, width


def _heading_at(centerline: Array, point: Array) -> float:
    s = arc_length(centerline)
    q, _ = project_points(centerline, s, np.asarray(point)[None])
    return float(np.interp(q[0], s, np.unwrap(polyline_headings(centerline))))


def _end_headings(centerline: Array) -> tuple[float, float]:
    """Headings over the first and the last ~2 m of a centerline (robust to end jitter)."""
    s = arc_length(centerline)
    d = min(2.0, 0.3 * s[-1]) if s[-1] > 0 else 0.0
    p0, p1 = centerline[0], np.array([np.interp(d, s, centerline[:, 0]), np.interp(d, s, centerline[:, 1])])
    q0 = np.array([np.interp(s[-1] - d, s, centerline[:, 0]), np.interp(s[-1] - d, s, centerline[:, 1])])
    q1 = centerline[-1]
    h0 = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
    h1 = math.atan2(q1[1] - q0[1], q1[0] - q0[0])
    return h0, h1


def turn_kind(centerline: Array) -> TurnKind:
    """Manoeuvre of a connector from its heading change (left = counter-clockwise)."""
    h0, h1 = _end_headings(centerline)
    change = float(wrap_angle(h1 - h0))
    total = float(np.sum(wrap_angle(np.diff(np.unwrap(polyline_headings(centerline))))))
    if abs(total) > abs(change) + math.pi / 2:  # a U-turn wraps through +-pi
        change = total
    if abs(change) < STRAIGHT_MAX_TURN:
        return TurnKind.STRAIGHT
    if abs(change) > UTURN_MIN_TURN:
        return TurnKind.UTURN
    return TurnKind.LEFT if change > 0 else TurnKind.RIGHT


class _UnionFind:
    def __init__(self, items) -> None:
        self.parent = {i: i for i in items}

    def find(self, i):
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, a, b) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)

    def groups(self) -> list[list]:
        out: dict = {}
        for i in self.parent:
            out.setdefault(self.find(i), []).append(i)
        return sorted((sorted(g) for g in out.values()), key=lambda g: g[0])


def _order_left_to_right(members: list[int], centre: dict[int, Array]) -> tuple[int, ...]:
    """Sort lanes by the lateral offset of their midpoint from the longest lane (left first)."""
    if len(members) == 1:
        return (members[0],)
    ref = max(members, key=lambda i: (float(arc_length(centre[i])[-1]), -i))
    ref_xy = centre[ref]
    ref_s = arc_length(ref_xy)
    lat = {}
    for i in members:
        xy = centre[i]
        mid = xy[len(xy) // 2]
        _, off = project_points(ref_xy, ref_s, mid[None])
        lat[i] = float(off[0])
    return tuple(sorted(members, key=lambda i: (-lat[i], i)))


def _routable(t: LaneType) -> bool:
    return t in (LaneType.VEHICLE, LaneType.BUS)


# ---------------------------------------------------------------------------- the adapter
def load_av2_map(path: Path, *, default_speed_limit: SpeedLimitSpec = None, name: str | None = None) -> RoadMap:
    """Read an Argoverse 2 ``log_map_archive_*.json`` into a :class:`RoadMap`.

    Args:
        path: the JSON file.
        default_speed_limit: speed limit [m/s] given to every lane (the maps have none): a number,
            a mapping city code -> value, or None for :data:`AV2_CITY_SPEED_LIMITS`.
        name: map name (default ``av2/<CITY>/<log id>`` from the file name).
    Raises:
        SahError: one line naming the file, when it is missing, not JSON, or not an AV2 map.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SahError(f"{path}: missing file") from None
    except OSError as e:
        raise SahError(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise SahError(f"{path}: not valid JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("lane_segments"), dict):
        raise SahError(f"{path}: not an Argoverse 2 map (no 'lane_segments' table)")
    code = city_code(path)
    limit = resolve_speed_limit(code, default_speed_limit)
    m = _MAP_NAME_RE.match(path.name)
    if name is None:
        name = f"av2/{code}/{m.group('log')}" if m else f"av2/{path.stem}"
    try:
        return _build(doc, limit, name)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise SahError(f"{path}: malformed map ({msg})") from None


def _build(doc: dict, limit: float, name: str) -> RoadMap:
    raw: dict[int, dict] = {}
    geom: dict[int, tuple[Array, Array, Array, float]] = {}
    for key, seg in doc["lane_segments"].items():
        if not isinstance(seg, dict):
            raise ValueError(f"lane segment {key} is not an object")
        lid = int(seg.get("id", key))
        what = f"lane segment {lid}"
        left = _points(seg["left_lane_boundary"], f"{what} left_lane_boundary")
        right = _points(seg["right_lane_boundary"], f"{what} right_lane_boundary")
        if len(left) < 2 or len(right) < 2:
            continue  # a degenerate (single-point) boundary: the lane cannot be drawn or followed
        lt = seg.get("lane_type", "VEHICLE")
        if lt not in _LANE_TYPES:
            raise ValueError(f"{what} has unknown lane_type {lt!r}")
        raw[lid] = {
            "intersection": bool(seg.get("is_intersection", False)),
            "type": _LANE_TYPES[lt],
            "left": _opt_id(seg.get("left_neighbor_id")),
            "right": _opt_id(seg.get("right_neighbor_id")),
            "succ": [int(x) for x in (seg.get("successors") or [])],
            "pred": [int(x) for x in (seg.get("predecessors") or [])],
        }
        geom[lid] = lane_geometry(left, right)
    ids = sorted(raw)
    centre = {i: geom[i][0] for i in ids}

    # topology: dangling ids dropped, successors and predecessors made consistent
    succ: dict[int, set[int]] = {i: set() for i in ids}
    pred: dict[int, set[int]] = {i: set() for i in ids}
    for i in ids:
        for j in raw[i]["succ"]:
            if j in raw and j != i:
                succ[i].add(j)
                pred[j].add(i)
        for j in raw[i]["pred"]:
            if j in raw and j != i:
                pred[i].add(j)
                succ[j].add(i)

    # neighbours: same direction and compatible types only; reciprocal links filled in
    def compatible(a: int, b: int) -> bool:
        if a == b or b not in raw:
            return False
        if _routable(raw[a]["type"]) != _routable(raw[b]["type"]):
            return False
        mid = centre[a][len(centre[a]) // 2]
        ha = _heading_at(centre[a], mid)
        hb = _heading_at(centre[b], mid)
        return abs(float(wrap_angle(ha - hb))) < math.pi / 2

    left_of: dict[int, int | None] = {}
    right_of: dict[int, int | None] = {}
    opposite_left: dict[int, int] = {}
    for i in ids:
        ln, rn = raw[i]["left"], raw[i]["right"]
        left_of[i] = ln if ln is not None and compatible(i, ln) else None
        right_of[i] = rn if rn is not None and compatible(i, rn) else None
        if ln is not None and ln in raw and ln != i and left_of[i] is None and _routable(raw[ln]["type"]):
            opposite_left[i] = ln
    for i in ids:
        if left_of[i] is not None and right_of[left_of[i]] is None:
            right_of[left_of[i]] = i
        if right_of[i] is not None and left_of[right_of[i]] is None:
            left_of[right_of[i]] = i

    # intersections: connectors that overlap or are linked
    conn = [i for i in ids if raw[i]["intersection"]]
    polys = {i: _lane_polygon(geom[i][1], geom[i][2]) for i in ids}
    uf_j = _UnionFind(conn)
    if conn:
        tree = STRtree([polys[i] for i in conn])
        a_idx, b_idx = tree.query([polys[i] for i in conn], predicate="intersects")
        for a, b in zip(a_idx, b_idx):
            uf_j.union(conn[a], conn[b])
        conn_set = set(conn)
        for i in conn:
            for j in (*succ[i], *pred[i], left_of[i], right_of[i]):
                if j in conn_set:
                    uf_j.union(i, j)
    junction_of: dict[int, int] = {}
    intersections: dict[int, Polygon] = {}
    for k, members in enumerate(uf_j.groups(), start=1):
        for i in members:
            junction_of[i] = k
        area = shapely.union_all([polys[i].buffer(0.1, join_style="mitre") for i in members])
        intersections[k] = area.buffer(-0.1, join_style="mitre")

    # roadblocks: neighbour groups (lanes and connectors apart), then connectors between the same roadblocks
    uf = _UnionFind(ids)
    for i in ids:
        for j in (left_of[i], right_of[i]):
            if j is not None and raw[i]["intersection"] == raw[j]["intersection"]:
                uf.union(i, j)
    base = {i: uf.find(i) for i in ids if not raw[i]["intersection"]}
    by_link: dict[tuple, list[int]] = {}
    for i in conn:
        ins = frozenset(base.get(j, ("lane", j)) for j in pred[i])
        outs = frozenset(base.get(j, ("lane", j)) for j in succ[i])
        if ins and outs:
            by_link.setdefault((ins, outs, _routable(raw[i]["type"])), []).append(i)
    for members in by_link.values():
        for j in members[1:]:
            uf.union(members[0], j)
    roadblocks: dict[int, Roadblock] = {}
    rb_of: dict[int, int] = {}
    for k, members in enumerate(uf.groups(), start=1):
        is_conn = raw[members[0]]["intersection"]
        juncs = sorted({junction_of[i] for i in members if i in junction_of})
        roadblocks[k] = Roadblock(k, _order_left_to_right(members, centre), is_connector=is_conn,
                                  intersection=juncs[0] if juncs else None)
        for i in members:
            rb_of[i] = k

    oncoming = _oncoming_lanes(ids, raw, centre, geom, polys, opposite_left)
    lanes: dict[int, Lane] = {}
    for i in ids:
        c, lb, rb, width = geom[i]
        is_conn = raw[i]["intersection"]
        lanes[i] = Lane(
            id=i, centerline=c, left_boundary=lb, right_boundary=rb, width=width, speed_limit=limit,
            roadblock=rb_of[i], left=left_of[i], right=right_of[i],
            predecessors=tuple(sorted(pred[i])), successors=tuple(sorted(succ[i])),
            is_connector=is_conn, turn=turn_kind(c) if is_conn else TurnKind.NONE,
            intersection=junction_of.get(i), lane_type=raw[i]["type"], oncoming=oncoming.get(i),
        )

    drivable = []
    for key, area in (doc.get("drivable_areas") or {}).items():
        xy = _points(area["area_boundary"], f"drivable area {key}")
        if len(xy) >= 3:
            poly = Polygon(xy)
            poly = poly if poly.is_valid else poly.buffer(0)
            if not poly.is_empty and poly.area > 0.0:
                drivable.append(poly)
    crosswalks = []
    for key, cw in (doc.get("pedestrian_crossings") or {}).items():
        pts = np.concatenate([_points(cw["edge1"], f"pedestrian crossing {key} edge1"),
                              _points(cw["edge2"], f"pedestrian crossing {key} edge2")])
        hull = MultiPoint([tuple(p) for p in pts]).convex_hull
        if hull.geom_type == "Polygon" and hull.area > 0.1:
            crosswalks.append(hull)
    return RoadMap(name=name, lanes=lanes, roadblocks=roadblocks, intersections=intersections,
                   crosswalks=tuple(crosswalks), extra_drivable=tuple(drivable))


def _lane_polygon(left: Array, right: Array) -> Polygon:
    poly = Polygon(np.concatenate([left, right[::-1]]))
    return poly if poly.is_valid else poly.buffer(0)


def _oncoming_lanes(ids, raw, centre, geom, polys, opposite_left) -> dict[int, int]:
    """For each vehicle/bus lane (not connectors), the nearest opposite-direction lane on its left."""
    cand = [i for i in ids if _routable(raw[i]["type"]) and not raw[i]["intersection"]]
    if not cand:
        return {}
    tree = STRtree([polys[i] for i in cand])
    out: dict[int, int] = {}
    for i in cand:
        if i in opposite_left and opposite_left[i] in cand:
            out[i] = opposite_left[i]
            continue
        c, lb, _, width = geom[i]
        mid = lb[len(lb) // 2]
        h = _heading_at(c, mid)
        probe = mid + 0.5 * np.array([-math.sin(h), math.cos(h)])  # just across the left boundary
        best, best_d = None, 1.5
        for k in tree.query(shapely.Point(*probe).buffer(1.5)):
            j = cand[int(k)]
            if j == i:
                continue
            hj = _heading_at(centre[j], probe)
            if abs(float(wrap_angle(hj - h))) < 2.0 * math.pi / 3:
                continue
            d = float(polys[j].distance(shapely.Point(*probe)))
            if d < best_d:
                best, best_d = j, d
        if best is not None:
            out[i] = best
    return out
