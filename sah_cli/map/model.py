"""The map model: lanes, lane connectors, roadblocks, intersections, crosswalks, lights, drivable area.

A :class:`RoadMap` is an immutable value built once (by a town builder or a real-map adapter) and
shared by the scenario generators, the simulator, the planners and the metrics. Spatial queries
go through shapely STRtrees built at construction; routes go through a networkx lane graph.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import networkx as nx
import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.strtree import STRtree

from sah_cli.geometry import Array, arc_length, polyline_headings, project_points, wrap_angle
from sah_cli.types import LaneType, LightState, TurnKind


@dataclass(frozen=True, eq=False)
class Lane:
    """A lane or a lane connector (``is_connector``), with its geometry and topology.

    ``centerline``, ``left_boundary`` and ``right_boundary`` are ``[P, 2]`` polylines in the
    direction of travel (0.5-1 m spacing for the centerline).
    """

    id: int
    centerline: Array
    left_boundary: Array
    right_boundary: Array
    width: float
    speed_limit: float  # [m/s]; nan when the map has none
    roadblock: int
    left: int | None = None  # neighbour lane in the same direction, to the left of travel
    right: int | None = None
    predecessors: tuple[int, ...] = ()
    successors: tuple[int, ...] = ()
    is_connector: bool = False
    turn: TurnKind = TurnKind.NONE
    light_group: int | None = None  # connectors only: the traffic-light group controlling it
    intersection: int | None = None
    lane_type: LaneType = LaneType.VEHICLE
    oncoming: int | None = None  # the nearest lane of the opposite direction (for overtakes)

    def __post_init__(self) -> None:
        for name in ("centerline", "left_boundary", "right_boundary"):
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.float64)
            if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 2:
                raise ValueError(f"lane {self.id}: {name} must be [P>=2, 2], got {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError(f"lane {self.id}: {name} has non-finite values")
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)

    @cached_property
    def s(self) -> Array:
        """Cumulative arc length of the centerline ``[P]``."""
        return arc_length(self.centerline)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @cached_property
    def headings(self) -> Array:
        return polyline_headings(self.centerline)

    @cached_property
    def polygon(self) -> Polygon:
        ring = np.concatenate([self.left_boundary, self.right_boundary[::-1]])
        poly = Polygon(ring)
        return poly if poly.is_valid else poly.buffer(0)


@dataclass(frozen=True, eq=False)
class Roadblock:
    """A group of same-direction lanes (or of connectors across one junction between two roads)."""

    id: int
    lanes: tuple[int, ...]  # ordered from the left of travel to the right
    is_connector: bool = False
    intersection: int | None = None


@dataclass(frozen=True, eq=False)
class LightProgram:
    """Fixed-time signal plan of one junction: phases of green groups, then yellow and all-red.

    Each phase ``k`` gives green to ``phases[k]`` (light-group ids) for ``green_s[k]`` seconds,
    then yellow for ``yellow_s`` and all-red for ``all_red_s``. The cycle starts at ``-offset_s``.
    """

    junction: int
    phases: tuple[tuple[int, ...], ...]
    green_s: tuple[float, ...]
    yellow_s: float = 3.0
    all_red_s: float = 2.0
    offset_s: float = 0.0

    @property
    def cycle_s(self) -> float:
        return float(sum(self.green_s) + len(self.phases) * (self.yellow_s + self.all_red_s))

    def states(self, t: Array) -> dict[int, np.ndarray]:
        """Light state of each group of this junction at times ``t`` ``[T]`` (uint8 ``[T]`` each)."""
        t = (np.asarray(t, dtype=np.float64) + self.offset_s) % self.cycle_s
        out = {g: np.full(t.shape, LightState.RED, dtype=np.uint8) for ph in self.phases for g in ph}
        start = 0.0
        for groups, green in zip(self.phases, self.green_s):
            g_on = (t >= start) & (t < start + green)
            y_on = (t >= start + green) & (t < start + green + self.yellow_s)
            for g in groups:
                out[g][g_on] = LightState.GREEN
                out[g][y_on] = LightState.YELLOW
            start += green + self.yellow_s + self.all_red_s
        return out


@dataclass(frozen=True, eq=False)
class RoadMap:
    """An immutable road map with spatial indices and a lane graph.

    Attributes:
        name: map name (e.g. ``boston/3`` or ``av2/<log>``).
        lanes: lane id -> :class:`Lane` (lanes and lane connectors).
        roadblocks: roadblock id -> :class:`Roadblock`.
        intersections: intersection id -> polygon.
        crosswalks: crosswalk polygons.
        carparks: car-park / pick-up-drop-off polygons (drivable).
        light_programs: junction id -> :class:`LightProgram`.
        left_hand: True where traffic drives on the left (Singapore).
    """

    name: str
    lanes: dict[int, Lane]
    roadblocks: dict[int, Roadblock]
    intersections: dict[int, Polygon] = field(default_factory=dict)
    crosswalks: tuple[Polygon, ...] = ()
    carparks: tuple[Polygon, ...] = ()
    light_programs: dict[int, LightProgram] = field(default_factory=dict)
    left_hand: bool = False
    extra_drivable: tuple[Polygon, ...] = ()

    def __post_init__(self) -> None:
        for lane in self.lanes.values():
            for ref in (*lane.successors, *lane.predecessors):
                if ref not in self.lanes:
                    raise ValueError(f"map {self.name}: lane {lane.id} refers to missing lane {ref}")
            if lane.roadblock not in self.roadblocks:
                raise ValueError(f"map {self.name}: lane {lane.id} refers to missing roadblock")

    # ------------------------------------------------------------------ indices
    @cached_property
    def lane_ids(self) -> np.ndarray:
        """Lane ids ``[L]`` in STRtree order."""
        return np.array(sorted(self.lanes), dtype=np.int64)

    @cached_property
    def _lane_tree(self) -> STRtree:
        return STRtree([self.lanes[i].polygon for i in self.lane_ids])

    @cached_property
    def drivable_area(self):
        """Union of lane, connector, intersection and car-park polygons (prepared for queries)."""
        parts = [self.lanes[i].polygon for i in self.lane_ids]
        parts += list(self.intersections.values()) + list(self.carparks) + list(self.extra_drivable)
        area = shapely.union_all([p.buffer(0.05) for p in parts]).buffer(-0.05)
        shapely.prepare(area)
        return area

    @cached_property
    def light_groups(self) -> tuple[int, ...]:
        """All traffic-light group ids, sorted."""
        return tuple(sorted({g for p in self.light_programs.values() for ph in p.phases for g in ph}))

    @cached_property
    def group_connectors(self) -> dict[int, tuple[int, ...]]:
        out: dict[int, list[int]] = {}
        for lane in self.lanes.values():
            if lane.light_group is not None:
                out.setdefault(lane.light_group, []).append(lane.id)
        return {g: tuple(sorted(v)) for g, v in out.items()}

    def light_states(self, t: Array) -> np.ndarray:
        """States ``[T, G]`` (uint8 LightState) of every group in :attr:`light_groups` at times ``t``."""
        t = np.asarray(t, dtype=np.float64)
        col = {g: k for k, g in enumerate(self.light_groups)}
        out = np.full((len(t), len(col)), LightState.UNKNOWN, dtype=np.uint8)
        for prog in self.light_programs.values():
            for g, st in prog.states(t).items():
                out[:, col[g]] = st
        return out

    # ------------------------------------------------------------------ queries
    def lanes_near(self, xy: Array, radius: float) -> list[int]:
        """Ids of lanes whose polygon lies within ``radius`` of the point ``xy``."""
        idx = self._lane_tree.query(shapely.Point(float(xy[0]), float(xy[1])).buffer(radius))
        return [int(self.lane_ids[i]) for i in np.sort(idx)]

    def lanes_in_box(self, xmin: float, ymin: float, xmax: float, ymax: float) -> list[int]:
        idx = self._lane_tree.query(shapely.box(xmin, ymin, xmax, ymax))
        return [int(self.lane_ids[i]) for i in np.sort(idx)]

    def lanes_containing(self, xy: Array) -> list[int]:
        idx = self._lane_tree.query(shapely.Point(float(xy[0]), float(xy[1])), predicate="intersects")
        return [int(self.lane_ids[i]) for i in np.sort(idx)]

    def lane_at(self, xy: Array, heading: float | None = None, max_dist: float = 5.0,
                among: set[int] | frozenset[int] | None = None) -> int | None:
        """The lane containing ``xy`` that best matches ``heading`` (else the nearest within max_dist);
        ``among`` restricts the candidates (e.g. to the lanes of a route)."""
        cands = self.lanes_containing(xy) or self.lanes_near(xy, max_dist)
        if among is not None:
            cands = [lid for lid in cands if lid in among]
        if not cands:
            return None
        best, best_cost = None, np.inf
        for lid in cands:
            lane = self.lanes[lid]
            s, lat = project_points(lane.centerline, lane.s, np.asarray(xy)[None, :2])
            cost = abs(lat[0])
            if heading is not None:
                h = np.interp(s[0], lane.s, np.unwrap(lane.headings))
                cost += 4.0 * abs(wrap_angle(h - heading))
            if cost < best_cost:
                best, best_cost = lid, cost
        return best

    def in_drivable_area(self, points: Array) -> np.ndarray:
        """Boolean ``[N]``: points ``[N, 2]`` inside the drivable area."""
        points = np.atleast_2d(points)
        return shapely.contains_xy(self.drivable_area, points[:, 0], points[:, 1])

    def distance_to_drivable(self, points: Array) -> Array:
        """Distance ``[N]`` of points ``[N, 2]`` outside the drivable area (0 inside)."""
        points = np.atleast_2d(points)
        out = np.zeros(len(points))
        outside = ~self.in_drivable_area(points)
        if outside.any():
            out[outside] = shapely.distance(self.drivable_area, shapely.points(points[outside]))
        return out

    # ------------------------------------------------------------------ graph
    @cached_property
    def graph(self) -> nx.DiGraph:
        """Lane graph: edges lane -> successor with weight = length of the successor."""
        g = nx.DiGraph()
        for lane in self.lanes.values():
            g.add_node(lane.id)
            for succ in lane.successors:
                g.add_edge(lane.id, succ, weight=self.lanes[succ].length)
        return g

    @cached_property
    def roadblock_graph(self) -> nx.DiGraph:
        g = nx.DiGraph()
        for rb in self.roadblocks:
            g.add_node(rb)
        for lane in self.lanes.values():
            for succ in lane.successors:
                g.add_edge(lane.roadblock, self.lanes[succ].roadblock)
        return g

    def route_lanes(self, start: int, goal: int) -> list[int]:
        """Shortest lane sequence from ``start`` to ``goal`` (Dijkstra over successors).

        Raises:
            nx.NetworkXNoPath: when ``goal`` cannot be reached without a lane change.
        """
        return nx.dijkstra_path(self.graph, start, goal, weight="weight")

    def neighbours(self, lane_id: int) -> tuple[int | None, int | None]:
        lane = self.lanes[lane_id]
        return lane.left, lane.right

    def roadblock_of(self, lane_id: int) -> int:
        return self.lanes[lane_id].roadblock

    def bounds(self) -> tuple[float, float, float, float]:
        pts = np.concatenate([lane.centerline for lane in self.lanes.values()])
        return float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max())

    def crop(self, xmin: float, ymin: float, xmax: float, ymax: float, name: str | None = None) -> RoadMap:
        """A sub-map with the lanes touching the box; references to dropped lanes are removed."""
        keep = set(self.lanes_in_box(xmin, ymin, xmax, ymax))
        lanes = {}
        for lid in sorted(keep):
            lane = self.lanes[lid]
            lanes[lid] = Lane(
                id=lane.id, centerline=lane.centerline, left_boundary=lane.left_boundary,
                right_boundary=lane.right_boundary, width=lane.width, speed_limit=lane.speed_limit,
                roadblock=lane.roadblock,
                left=lane.left if lane.left in keep else None,
                right=lane.right if lane.right in keep else None,
                predecessors=tuple(p for p in lane.predecessors if p in keep),
                successors=tuple(s for s in lane.successors if s in keep),
                is_connector=lane.is_connector, turn=lane.turn, light_group=lane.light_group,
                intersection=lane.intersection, lane_type=lane.lane_type,
                oncoming=lane.oncoming if lane.oncoming in keep else None,
            )
        rbs = {}
        for rb in self.roadblocks.values():
            members = tuple(lid for lid in rb.lanes if lid in keep)
            if members:
                rbs[rb.id] = Roadblock(rb.id, members, rb.is_connector, rb.intersection)
        box = shapely.box(xmin, ymin, xmax, ymax)
        used_junctions = {ln.intersection for ln in lanes.values() if ln.intersection is not None}
        return RoadMap(
            name=name or self.name,
            lanes=lanes,
            roadblocks=rbs,
            intersections={k: v for k, v in self.intersections.items() if k in used_junctions},
            crosswalks=tuple(c for c in self.crosswalks if c.intersects(box)),
            carparks=tuple(c for c in self.carparks if c.intersects(box)),
            light_programs={k: v for k, v in self.light_programs.items() if k in used_junctions},
            left_hand=self.left_hand,
            extra_drivable=tuple(c for c in self.extra_drivable if c.intersects(box)),
        )
