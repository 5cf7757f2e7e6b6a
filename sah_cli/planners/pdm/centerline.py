"""PDM stage 1: route correction, starting lane and the centerline (Dijkstra over the route lanes).

Re-implements PDM's route handling on a :class:`~sah_cli.map.model.RoadMap`
(pdm_nuplan_facts.md A.2-A.4). Our route is a tuple of roadblock ids; a roadblock's lanes (or lane
connectors) are ``road_map.roadblocks[rb].lanes``.

Route correction (once, at the first call):

0. A route that revisits a roadblock is cut before the repeat (our generator's routes may loop
   around a block; PDM deduplicates instead, which leaves a gap that fix 2 would re-fill).
1. Ego off-route: a backward BFS from the first route roadblock to the ego's roadblock candidates
   (depth 15), else a forward BFS from the ego's roadblock to one of the first 3 route roadblocks
   (depth 30).
2. Gaps between consecutive route roadblocks are filled by a forward BFS (depth 30).
3. Loops: the route ends before a connector roadblock whose polygon overlaps an earlier one by
   more than 1 m^2.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable

import networkx as nx
import numpy as np
import shapely

from sah_cli.geometry import box_corners, wrap_angle
from sah_cli.map.model import RoadMap
from sah_cli.planners.pdm.config import DEFAULT_ROUTE, RouteConfig
from sah_cli.planners.pdm.path import Path
from sah_cli.sim.types import PACIFICA, VehicleParameters


def route_lanes(road_map: RoadMap, route: Iterable[int]) -> frozenset[int]:
    """Ids of every lane / lane connector of the route roadblocks present in the map."""
    return frozenset(lid for rb in route if rb in road_map.roadblocks for lid in road_map.roadblocks[rb].lanes)


def _nearest_vertex(road_map: RoadMap, lane_id: int, xy: np.ndarray) -> tuple[float, float]:
    """(distance [m], heading [rad]) of the lane centerline vertex nearest to ``xy``."""
    lane = road_map.lanes[lane_id]
    d = np.hypot(lane.centerline[:, 0] - xy[0], lane.centerline[:, 1] - xy[1])
    k = int(np.argmin(d))
    return float(d[k]), float(lane.headings[k])


# ------------------------------------------------------------------------------------ route fixes
def _bfs(graph: nx.DiGraph, source: int, targets: set[int], max_depth: int, forward: bool) -> list[int] | None:
    """Shortest roadblock chain (in driving order) between ``source`` and any of ``targets``.

    ``forward``: from ``source`` along successors; otherwise from ``source`` back along
    predecessors (the chain then ends at ``source``).
    """
    if source not in graph:
        return None
    step = graph.successors if forward else graph.predecessors
    parent: dict[int, int | None] = {source: None}
    frontier = [source]
    hit = source if source in targets else None
    depth = 0
    while hit is None and frontier and depth < max_depth:
        nxt = []
        for u in frontier:
            for v in sorted(step(u)):
                if v in parent:
                    continue
                parent[v] = u
                if v in targets:
                    hit = v
                    break
                nxt.append(v)
            if hit is not None:
                break
        frontier, depth = nxt, depth + 1
    if hit is None:
        return None
    chain = [hit]
    while parent[chain[-1]] is not None:
        chain.append(parent[chain[-1]])
    # chain runs hit -> source; forward search wants source -> hit, backward already is driving order
    return chain[::-1] if forward else chain


def roadblock_candidates(road_map: RoadMap, rear_axle: np.ndarray, route: tuple[int, ...], cfg: RouteConfig
                         ) -> tuple[int | None, list[int]]:
    """The ego's current roadblock and its candidates (PDM ``get_current_roadblock_candidates``).

    Candidates: roadblocks whose lanes intersect the square of half side ``candidate_radius``
    around the rear axle, else the nearest lane roadblock and the nearest connector roadblock. The
    current one: a qualifying (heading error and displacement below the limits) on-route
    candidate with the smallest displacement, else a qualifying off-route one, else the candidate
    with the smallest displacement.
    """
    x, y, yaw = (float(v) for v in rear_axle[:3])
    r = cfg.candidate_radius
    box = shapely.box(x - r, y - r, x + r, y + r)
    near = road_map.lanes_in_box(x - r, y - r, x + r, y + r)
    lanes = [lid for lid in near if road_map.lanes[lid].polygon.intersects(box)]
    if not lanes:
        around = road_map.lanes_near(np.array([x, y]), 50.0)
        if not around:
            return None, []
        dist = shapely.distance(np.array([road_map.lanes[i].polygon for i in around]), shapely.Point(x, y))
        for connector in (False, True):
            kind = [(d, lid) for d, lid in zip(dist, around) if road_map.lanes[lid].is_connector == connector]
            if kind:
                lanes.append(min(kind)[1])
    candidates = list(dict.fromkeys(road_map.lanes[lid].roadblock for lid in lanes))
    on_route = set(route)
    best: dict[str, tuple[float, int]] = {}
    for rb in candidates:
        for lid in road_map.roadblocks[rb].lanes:
            disp, heading = _nearest_vertex(road_map, lid, np.array([x, y]))
            ok = abs(float(wrap_angle(heading - yaw))) < cfg.max_heading_error and disp < cfg.max_displacement
            for key, use in (("route", ok and rb in on_route), ("off", ok), ("any", True)):
                if use and (key not in best or disp < best[key][0]):
                    best[key] = (disp, rb)
    for key in ("route", "off", "any"):
        if key in best:
            return best[key][1], candidates
    return None, candidates


def _cut_repeats(route: tuple[int, ...]) -> tuple[int, ...]:
    seen: set[int] = set()
    for i, rb in enumerate(route):
        if rb in seen:
            return route[:i]
        seen.add(rb)
    return route


def _cut_connector_loops(road_map: RoadMap, route: list[int], min_area: float) -> list[int]:
    polys: list = []
    for i, rb in enumerate(route):
        block = road_map.roadblocks[rb]
        if not block.is_connector:
            continue
        poly = shapely.union_all([road_map.lanes[lid].polygon for lid in block.lanes])
        if any(poly.intersection(p).area > min_area for p in polys):
            return route[:i]
        polys.append(poly)
    return route


def correct_route(road_map: RoadMap, route: tuple[int, ...], rear_axle: np.ndarray,
                  cfg: RouteConfig = DEFAULT_ROUTE) -> tuple[int, ...]:
    """The route repaired as PDM does at its first iteration (module docstring, steps 0-3).

    Args:
        route: roadblock ids in driving order.
        rear_axle: ``[>=3]`` ego rear-axle pose (x, y, yaw).
    Returns:
        The corrected roadblock ids (only roadblocks of the map).
    """
    graph = road_map.roadblock_graph
    fixed = list(_cut_repeats(tuple(rb for rb in route if rb in road_map.roadblocks)))
    start, candidates = roadblock_candidates(road_map, np.asarray(rear_axle), tuple(fixed), cfg)
    # 1. ego off-route
    if start is not None and (not fixed or start not in fixed):
        path = _bfs(graph, fixed[0], set(candidates), cfg.backward_depth, forward=False) if fixed else None
        if path is not None:
            fixed = path[:-1] + fixed
        else:
            path = _bfs(graph, start, set(fixed[: cfg.forward_targets]), cfg.forward_depth, forward=True)
            if path is not None:
                end = fixed.index(path[-1])
                fixed = path + fixed[end + 1:]
            elif not fixed:
                fixed = [start]
    # 2. gaps
    i = 0
    while i < len(fixed) - 1:
        if not graph.has_edge(fixed[i], fixed[i + 1]):
            path = _bfs(graph, fixed[i], {fixed[i + 1]}, cfg.forward_depth, forward=True)
            if path is not None and len(path) >= 3:
                fixed[i + 1:i + 1] = path[1:-1]
                i += len(path) - 2
        i += 1
    # 3. loops
    fixed = _cut_connector_loops(road_map, list(_cut_repeats(tuple(fixed))), cfg.loop_overlap_area)
    return tuple(fixed)


# ------------------------------------------------------------------------------------ starting lane
def starting_lane(road_map: RoadMap, lanes_on_route: frozenset[int], ego_state: np.ndarray,
                  candidates: Iterable[int] | None = None, params: VehicleParameters = PACIFICA) -> int | None:
    """The route lane the ego is on (PDM ``_get_starting_lane``, A.3).

    Among the on-route lanes whose polygon contains the rear axle, the one whose nearest
    centerline vertex heading is closest to the ego heading. Fallback: the first route lane
    containing the ego centre, else the route lane nearest to the ego footprint.

    Args:
        lanes_on_route: ids of the route lanes.
        ego_state: ``[>=3]`` rear-axle pose.
        candidates: lane ids to consider for the first test (default: every lane of the map).
    """
    x, y, yaw = (float(v) for v in ego_state[:3])
    allowed = lanes_on_route if candidates is None else lanes_on_route.intersection(candidates)
    here = [lid for lid in road_map.lanes_containing(np.array([x, y])) if lid in allowed]
    if here:
        errs = [abs(float(wrap_angle(_nearest_vertex(road_map, lid, np.array([x, y]))[1] - yaw))) for lid in here]
        return here[int(np.argmin(errs))]
    if not lanes_on_route:
        return None
    d = params.rear_axle_to_center
    cx, cy = x + d * np.cos(yaw), y + d * np.sin(yaw)
    ids = sorted(lanes_on_route)
    polys = np.array([road_map.lanes[lid].polygon for lid in ids])
    inside = shapely.contains_xy(polys, cx, cy)
    if inside.any():
        return ids[int(np.flatnonzero(inside)[0])]
    footprint = shapely.Polygon(box_corners(cx, cy, yaw, params.length, params.width))
    return ids[int(np.argmin(shapely.distance(polys, footprint)))]


# ------------------------------------------------------------------------------------ centerline
def dijkstra_lanes(road_map: RoadMap, start: int, allowed: frozenset[int], target_roadblock: int
                   ) -> tuple[list[int], bool]:
    """Cheapest lane chain from ``start`` to a lane of ``target_roadblock`` (PDM ``Dijkstra``).

    Nodes are the ``allowed`` lanes, edges lane -> successor, the cost of an edge is the length
    of the lane it enters, the start costs 1. If the target cannot be reached, the chain ends at
    the deepest expanded lane with the lowest cost (``found`` False).

    Returns:
        (lane ids from ``start``, found).
    """
    cost = {start: 1.0}
    depth = {start: 0}
    parent: dict[int, int | None] = {start: None}
    done: set[int] = set()
    heap = [(1.0, start)]
    goal = None
    while heap:
        c, u = heapq.heappop(heap)
        if u in done:
            continue
        done.add(u)
        if road_map.lanes[u].roadblock == target_roadblock:
            goal = u
            break
        for v in road_map.lanes[u].successors:
            if v not in allowed or v in done:
                continue
            nc = c + road_map.lanes[v].length
            if nc < cost.get(v, np.inf):
                cost[v], depth[v], parent[v] = nc, depth[u] + 1, u
                heapq.heappush(heap, (nc, v))
    found = goal is not None
    if not found:
        deepest = max(depth[u] for u in done)
        goal = min((u for u in done if depth[u] == deepest), key=lambda u: cost[u])
    chain = [goal]
    while parent[chain[-1]] is not None:
        chain.append(parent[chain[-1]])
    return chain[::-1], found


def build_centerline(road_map: RoadMap, route: tuple[int, ...], start_lane: int, search_depth: int = 30
                     ) -> tuple[Path, tuple[int, ...], bool]:
    """The centerline from the starting lane through the route window (A.4).

    The window starts at the starting lane's roadblock in ``route`` (the first roadblock when it
    is not on the route) and holds up to ``search_depth`` roadblocks; its last one is the target.

    Returns:
        (path of the concatenated lane centerlines, the lane ids, whether the target was reached).
    """
    rb = road_map.lanes[start_lane].roadblock
    first = route.index(rb) if rb in route else 0
    window = route[first:first + search_depth]
    target = window[-1] if window else rb
    lanes, found = dijkstra_lanes(road_map, start_lane, route_lanes(road_map, route) | {start_lane}, target)
    xy = np.concatenate([road_map.lanes[lid].centerline for lid in lanes])
    return Path(xy), tuple(lanes), found
