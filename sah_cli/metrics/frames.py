"""Metrics stage, shared precomputation: ego footprints per frame and the map objects under them.

Most nuPlan metrics read the same map look-ups of the driven ego. The devkit's ``ego_lane_change``
metric computes them once and the others reuse them. This module does the same once per run,
with one batched point-in-polygon query for every point of the run:

- ``route``: per frame, the lanes or lane connectors under the ego *centre* (devkit
  ``route_extractor.get_route``, with its candidate-set tracking, the "stay on the previous
  connector within 5 m" rule and the ``remove_extra_lane_connectors`` clean-up).
- ``corner_route``: per frame and corner (FL, RL, RR, FR), the lanes or connectors under each
  corner (devkit ``extract_corners_route``, including its candidate sets).
- ``in_common``: per frame, whether the four corners share a common or connected lane/connector
  set (devkit ``extract_common_or_connecting_route_objs``). False means "in several lanes or in the
  non-drivable area", which makes lateral collisions at-fault and widens the TTC check.

How nuPlan map objects map onto :class:`~sah_cli.map.model.RoadMap`:
LANE = a ``Lane`` with ``is_connector=False``; LANE_CONNECTOR = ``is_connector=True``; a baseline
path = ``Lane.centerline``; incoming/outgoing edges = ``predecessors``/``successors``; ROADBLOCK and
ROADBLOCK_CONNECTOR = ``Roadblock``, whose polygon is taken as the union of its lanes' polygons (so
"the roadblock contains p" = "one of its lanes contains p"); INTERSECTION = ``RoadMap.intersections``;
DRIVABLE_AREA = the lane, connector, intersection, car-park and extra drivable polygons (the parts
of ``RoadMap.drivable_area``, queried one by one through a tree). The devkit's
``get_one_map_object`` expects at most one lane per point. A point on the shared boundary of two
lanes (measure zero) is given to the lane whose centerline is nearer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.strtree import STRtree

from sah_cli.geometry import Array, box_corners, project_points
from sah_cli.map.model import RoadMap
from sah_cli.sim.types import PACIFICA, VehicleParameters, rear_axle_to_center
from sah_cli.types import StateIdx

#: Corner order used by the devkit's ``car_footprint.all_corners()`` (and here): FL, RL, RR, FR.
#: ``geometry.box_corners`` returns FL, FR, RR, RL; this index reorders it.
DEVKIT_CORNER_ORDER = (0, 3, 2, 1)
PREVIOUS_CONNECTOR_RADIUS_M = 5.0  # get_route keeps the previous connector within this distance

LaneIds = tuple[int, ...]


@dataclass(frozen=True, eq=False)
class MapIndex:
    """Spatial look-ups of one map, built once per evaluation.

    Attributes:
        map: the road map.
        lane_ids: ``[L]`` lane ids in tree order.
        polygons: ``[L]`` the lane (and connector) polygons, prepared for point tests.
        tree: STRtree over ``polygons``.
        intersections: union of the intersection polygons (prepared), or None.
        drivable: STRtree over every drivable polygon (lanes, connectors, intersections, car
            parks, extra drivable areas), prepared.
    """

    map: RoadMap
    lane_ids: np.ndarray
    polygons: np.ndarray
    tree: STRtree
    intersections: object | None
    drivable: STRtree

    def is_connector(self, lane_id: int) -> bool:
        return self.map.lanes[lane_id].is_connector


def build_index(road_map: RoadMap) -> MapIndex:
    """The :class:`MapIndex` of ``road_map``."""
    ids = np.array(sorted(road_map.lanes), dtype=np.int64)
    polygons = np.empty(len(ids), dtype=object)
    polygons[:] = [road_map.lanes[int(i)].polygon for i in ids]
    # Preparing caches a point-location index on the (immutable) lane polygons; a point test on
    # these ~400-vertex strips is then ~20x faster than the tree's own predicate query.
    shapely.prepare(polygons)
    inter = None
    if road_map.intersections:
        inter = shapely.union_all(list(road_map.intersections.values()))
        shapely.prepare(inter)
    others = [*road_map.intersections.values(), *road_map.carparks, *road_map.extra_drivable]
    drivable = np.empty(len(ids) + len(others), dtype=object)
    drivable[:] = [*polygons, *others]
    shapely.prepare(drivable)
    return MapIndex(road_map, ids, polygons, STRtree(polygons), inter, STRtree(drivable))


def in_drivable_area(index: MapIndex, points: Array) -> np.ndarray:
    """Boolean ``[P]``: points ``[P, 2]`` inside some drivable polygon (nuPlan's DRIVABLE_AREA layer)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.zeros(len(points), dtype=bool)
    if len(points):
        pi, gi = index.drivable.query(shapely.points(points))
        hit = shapely.intersects_xy(index.drivable.geometries[gi], points[pi, 0], points[pi, 1])
        out[pi[hit]] = True
    return out


def distance_to_drivable(index: MapIndex, points: Array) -> np.ndarray:
    """Distance ``[P]`` [m] of points ``[P, 2]`` to the nearest drivable polygon (inf: the map has none).

    The devkit's ``get_distance_to_nearest_map_object(DRIVABLE_AREA)``. This is also the distance to
    the union of the polygons, without building the union (``RoadMap.drivable_area``, ~0.1 s per map).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out = np.full(len(points), np.inf)
    if len(points) and len(index.drivable):
        (pi, _), dist = index.drivable.query_nearest(shapely.points(points), return_distance=True, all_matches=False)
        out[pi] = dist
    return out


def lanes_containing(index: MapIndex, points: Array) -> list[LaneIds]:
    """Lanes and connectors whose polygon contains each point.

    Args:
        points: ``[P, 2]``.
    Returns:
        ``P`` sorted tuples of lane ids (empty off the lanes).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    out: list[LaneIds] = [()] * len(points)
    if not len(points) or not len(index.lane_ids):
        return out
    pi, li = index.tree.query(shapely.points(points))  # bounding boxes, then the exact test
    inside = shapely.intersects_xy(index.polygons[li], points[pi, 0], points[pi, 1])
    pi, li = pi[inside], li[inside]
    if not len(pi):
        return out
    order = np.lexsort((index.lane_ids[li], pi))
    pi, ids = pi[order], index.lane_ids[li][order]
    starts = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
    ends = np.r_[starts[1:], len(pi)]
    for a, b in zip(starts.tolist(), ends.tolist()):
        out[int(pi[a])] = tuple(ids[a:b].tolist())
    return out


def in_intersection(index: MapIndex, points: Array) -> np.ndarray:
    """Boolean ``[P]``: points ``[P, 2]`` inside an intersection polygon."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if index.intersections is None or not len(points):
        return np.zeros(len(points), dtype=bool)
    return shapely.contains_xy(index.intersections, points[:, 0], points[:, 1])


def route_objects(index: MapIndex, hits: LaneIds, xy: Array) -> LaneIds:
    """The devkit's ``get_current_route_objects``: the lane under ``xy``, else all its connectors."""
    lanes = [lid for lid in hits if not index.is_connector(lid)]
    if len(lanes) == 1:
        return (lanes[0],)
    if lanes:
        def lateral(lid: int) -> float:
            ln = index.map.lanes[lid]
            return abs(float(project_points(ln.centerline, ln.s, np.asarray(xy)[None, :2])[1][0]))

        return (min(lanes, key=lateral),)
    return hits


def objects_with_candidates(index: MapIndex, hits: LaneIds, candidates: LaneIds) -> LaneIds:
    """The devkit's ``get_route_obj_with_candidates``: the candidates containing the point or, for a
    single candidate, its successors containing the point."""
    inside = tuple(c for c in candidates if c in hits)
    if not inside and len(candidates) == 1:
        inside = tuple(s for s in index.map.lanes[candidates[0]].successors if s in hits)
    return inside


def lane_route(index: MapIndex, xy: Array, hits: list[LaneIds], intersection: np.ndarray) -> list[LaneIds]:
    """The devkit's ``get_route``: lanes/connectors of each pose of a driven path.

    Args:
        xy: ``[T, 2]`` centre positions.
        hits: per pose, the lanes containing it (:func:`lanes_containing`).
        intersection: ``[T]`` pose inside an intersection.
    Returns:
        ``T`` tuples of lane ids (empty where the pose is off the lanes).
    """
    route: list[LaneIds] = []
    cur: LaneIds = ()
    for i in range(len(hits)):
        if cur:
            cur = objects_with_candidates(index, hits[i], cur)
        if not cur:
            cur = route_objects(index, hits[i], xy[i])
            prev = route[-1] if route else ()
            if (i > 1 and prev and index.is_connector(prev[0])
                    and ((cur and index.is_connector(cur[0])) or (not cur and intersection[i]))):
                p = shapely.Point(float(xy[i, 0]), float(xy[i, 1]))
                near = tuple(c for c in prev if index.map.lanes[c].polygon.distance(p) < PREVIOUS_CONNECTOR_RADIUS_M)
                if near:
                    cur = near
        route.append(cur)
    return remove_extra_lane_connectors(index, route)


def remove_extra_lane_connectors(index: MapIndex, route: list[LaneIds]) -> list[LaneIds]:
    """The devkit's clean-up pass, from the last frame backwards: a frame with several connectors
    takes the next frame's objects when those are a subset (an empty next frame counts as a subset,
    as in the devkit), else keeps the connectors leading into the next frame's lane."""
    rev = list(route[::-1])
    for k in range(1, len(rev)):
        objs = rev[k]
        if len(objs) <= 1:
            continue
        later = rev[k - 1]
        if len(objs) > len(later) and all(o in objs for o in later):
            rev[k] = later
        if later and not index.is_connector(later[0]):
            incoming = index.map.lanes[later[0]].predecessors
            keep = tuple(o for o in objs if o in incoming)
            if keep:
                rev[k] = keep
    return rev[::-1]


def simplify_route(route: list[LaneIds]) -> list[LaneIds]:
    """The devkit's ``get_route_simplified``: drop frames that repeat an object of the previous entry."""
    first = next((i for i, r in enumerate(route) if r), None)
    if first is None:
        return []
    out = [route[first]]
    for objs in route[first + 1:]:
        if objs and not any(o in objs for o in out[-1]):
            out.append(objs)
    return out


def corner_route(index: MapIndex, corners: Array, hits: list[tuple[LaneIds, ...]]) -> list[tuple[LaneIds, ...]]:
    """The devkit's ``extract_corners_route``.

    Args:
        corners: ``[T, 4, 2]`` in the order FL, RL, RR, FR.
        hits: per frame, the lanes containing each of the 4 corners.
    Returns:
        ``T`` 4-tuples (one per corner) of lane-id tuples.
    """
    out = []
    cand: list[int] = []
    for i in range(len(hits)):
        objs = []
        nxt: list[int] = []
        for k in range(4):
            ro: LaneIds = ()
            if cand:
                ro = objects_with_candidates(index, hits[i][k], tuple(cand))
            if not ro:
                ro = route_objects(index, hits[i][k], corners[i, k])
                if i == 1:  # devkit: the candidate set grows while its second frame is processed
                    cand += [o for o in ro if o not in cand]
            nxt += [o for o in ro if o not in nxt]
            objs.append(ro)
        out.append(tuple(objs))
        cand = nxt
    return out


def common_or_connected(index: MapIndex, corners: tuple[LaneIds, ...]) -> frozenset[int] | None:
    """The devkit's ``extract_common_or_connecting_route_objs`` for one frame.

    Args:
        corners: lane ids under FL, RL, RR, FR.
    Returns:
        The common (or front/rear connected) lane ids; an empty set when every corner is off the
        lanes; None when some corner is off the lanes or the corners are in unrelated lanes.
    """
    empty = [not c for c in corners]
    if all(empty):
        return frozenset()
    if any(empty):
        return None
    fl, rl, rr, fr = (set(c) for c in corners)
    common = fl & rl & rr & fr
    if common:
        return frozenset(common)
    lanes = index.map.lanes
    rr_out = rr | {s for o in rr for s in lanes[o].successors}
    rl_out = rl | {s for o in rl for s in lanes[o].successors}
    if not ((rl & rr_out) | (rr & rl_out)):
        return None
    fl_in = fl | {p for o in fl for p in lanes[o].predecessors}
    fr_in = fr | {p for o in fr for p in lanes[o].predecessors}
    connected = (fl_in & rr_out) & (fr_in & rl_out)
    return frozenset(connected) if connected else None


@dataclass(frozen=True, eq=False)
class PathLookup:
    """Map look-ups of a sequence of box-centre poses (the ego's or the expert's).

    Attributes:
        center: ``[T, 3]`` x, y, yaw of the box centre.
        hits: per pose, the lanes containing it.
        route: per pose, its lanes/connectors as in :func:`lane_route`.
    """

    center: np.ndarray
    hits: tuple[LaneIds, ...]
    route: tuple[LaneIds, ...]

    def roadblocks(self, index: MapIndex) -> list[frozenset[int]]:
        """Per pose, the roadblocks whose (lane-union) polygon contains it."""
        lanes = index.map.lanes
        return [frozenset(lanes[lid].roadblock for lid in h) for h in self.hits]


def path_lookup(index: MapIndex, center: Array) -> PathLookup:
    """:class:`PathLookup` of box-centre poses ``[T, 3]``."""
    center = np.asarray(center, dtype=np.float64).reshape(-1, 3)
    hits = lanes_containing(index, center[:, :2])
    route = lane_route(index, center[:, :2], hits, in_intersection(index, center[:, :2]))
    return PathLookup(center, tuple(hits), tuple(route))


@dataclass(frozen=True, eq=False)
class EgoFrames:
    """Everything the metrics share about the driven ego, one entry per frame.

    Attributes:
        rear: ``[T, 3]`` rear-axle poses.
        path: centre poses with their lanes (:class:`PathLookup`).
        corners: ``[T, 4, 2]`` footprint corners FL, RL, RR, FR.
        speed: ``[T]`` rear-axle speed [m/s].
        corner_route: per frame, the lanes under the 4 corners.
        in_common: ``[T]`` corners in a common or connected lane set.
        rear_in_intersection: ``[T]`` rear axle inside an intersection polygon.
        dt: frame spacing [s].
        params: the vehicle.
    """

    rear: np.ndarray
    path: PathLookup
    corners: np.ndarray
    speed: np.ndarray
    corner_route: tuple[tuple[LaneIds, ...], ...]
    in_common: np.ndarray
    rear_in_intersection: np.ndarray
    dt: float
    params: VehicleParameters

    @property
    def center(self) -> np.ndarray:
        return self.path.center

    @property
    def route(self) -> tuple[LaneIds, ...]:
        return self.path.route

    @property
    def num_frames(self) -> int:
        return len(self.rear)


def ego_footprint(rear: Array, params: VehicleParameters = PACIFICA) -> tuple[Array, Array]:
    """Box centres ``[T, 3]`` and corners ``[T, 4, 2]`` (FL, RL, RR, FR) of rear-axle poses ``[T, >=3]``."""
    center = rear_axle_to_center(rear, params)
    corners = box_corners(center[:, 0], center[:, 1], center[:, 2], params.length, params.width)
    return center, corners[:, list(DEVKIT_CORNER_ORDER)]


def ego_frames(index: MapIndex, ego: Array, dt: float, params: VehicleParameters = PACIFICA) -> EgoFrames:
    """Compute the shared per-frame look-ups of a driven ego.

    Args:
        index: the map's :class:`MapIndex`.
        ego: ``[T, S]`` ego states (rear axle, :class:`~sah_cli.types.StateIdx`).
        dt: frame spacing [s].
    """
    ego = np.asarray(ego, dtype=np.float64)
    T = len(ego)
    rear = ego[:, :3].copy()
    center, corners = ego_footprint(rear, params)
    # One query for every point of the run: centres, corners and rear axles.
    pts = np.concatenate([center[:, :2], corners.reshape(-1, 2), rear[:, :2]])
    hits = lanes_containing(index, pts)
    center_hits = hits[:T]
    corner_hits = [tuple(hits[T + 4 * i: T + 4 * i + 4]) for i in range(T)]
    inter = in_intersection(index, np.concatenate([center[:, :2], rear[:, :2]]))
    route = lane_route(index, center[:, :2], center_hits, inter[:T])
    corners_rt = corner_route(index, corners, corner_hits)
    cache: dict[tuple[LaneIds, ...], bool] = {}
    in_common = np.zeros(T, dtype=bool)
    for i, c in enumerate(corners_rt):
        if c not in cache:
            cache[c] = bool(common_or_connected(index, c))
        in_common[i] = cache[c]
    speed = np.hypot(ego[:, StateIdx.VX], ego[:, StateIdx.VY])
    return EgoFrames(rear=rear, path=PathLookup(center, tuple(center_hits), tuple(route)), corners=corners,
                     speed=speed, corner_route=tuple(corners_rt), in_common=in_common,
                     rear_in_intersection=inter[T:], dt=float(dt), params=params)
