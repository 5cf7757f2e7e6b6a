"""Reference paths over the lane graph: a lane sequence concatenated into one polyline.

The expert driver (and later the reactive agents) follow a :class:`LanePath`: arc length ``s``
along the concatenated centerlines, with per-point lane index, speed limit and curvature, and the
start offset of every lane of the path (to place other road users on it).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from sah_cli.geometry import Array, arc_length, interpolate_polyline, wrap_angle
from sah_cli.map.model import RoadMap
from sah_cli.types import TurnKind


@dataclass(frozen=True, eq=False)
class LanePath:
    """A path along consecutive lanes.

    Attributes:
        lanes: lane ids in driving order.
        xy: ``[M, 2]`` points; ``s`` ``[M]`` arc length; ``heading`` ``[M]``.
        lane_pos: ``[M]`` index into ``lanes`` of each point.
        speed_limit: ``[M]`` [m/s] (nan where the map has none).
        curvature: ``[M]`` [1/m], smoothed.
        lane_start: lane id -> arc length of that lane's first point on the path (may be
            negative for look-back lanes before the path start, which carry no geometry).
        end_kind: ``"exit"`` (the route ends here: the driver leaves the scene), ``"blocked"``
            (the lane does not continue along the route: a lane change is needed) or ``"goal"``.
    """

    lanes: tuple[int, ...]
    xy: Array
    s: Array
    heading: Array
    lane_pos: np.ndarray
    speed_limit: Array
    curvature: Array
    lane_start: dict[int, float]
    end_kind: str

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def point(self, s: Array) -> Array:
        return interpolate_polyline(self.xy, self.s, s)

    def heading_at(self, s: Array) -> Array:
        return wrap_angle(np.interp(np.clip(s, 0.0, self.s[-1]), self.s, self.heading_unwrapped))

    @cached_property
    def heading_unwrapped(self) -> Array:
        return np.unwrap(self.heading)

    @cached_property
    def _lists(self) -> tuple[list, list, list, list, list]:
        return (self.s.tolist(), self.xy[:, 0].tolist(), self.xy[:, 1].tolist(),
                self.heading_unwrapped.tolist(), self.lane_pos.tolist())

    def _seg(self, s: float) -> tuple[int, float]:
        sl = self._lists[0]
        k = min(max(bisect.bisect_right(sl, s) - 1, 0), len(sl) - 2)
        ds = sl[k + 1] - sl[k]
        u = min(max((s - sl[k]) / ds, 0.0), 1.0) if ds > 0 else 0.0
        return k, u

    def point1(self, s: float) -> tuple[float, float, float]:
        """Scalar fast path: (x, y, heading) at arc length ``s`` (clipped to the path)."""
        k, u = self._seg(s)
        _, xs, ys, hs, _ = self._lists
        h = hs[k] + u * (hs[k + 1] - hs[k])
        return xs[k] + u * (xs[k + 1] - xs[k]), ys[k] + u * (ys[k + 1] - ys[k]), math.remainder(h, math.tau)

    @cached_property
    def _curv_list(self) -> list:
        return self.curvature.tolist()

    def curvature1(self, s: float) -> float:
        """Scalar fast path: the path curvature at arc length ``s`` (linear interpolation)."""
        k, u = self._seg(s)
        c = self._curv_list
        return c[k] + u * (c[k + 1] - c[k])

    def lane_at(self, s: float) -> int:
        sl = self._lists[0]
        k = min(max(bisect.bisect_right(sl, s) - 1, 0), len(sl) - 1)
        return self.lanes[self._lists[4][k]]

    def remaining_to_end(self, s: float) -> float:
        return self.length - s


def build_path(road_map: RoadMap, lanes: list[int], end_kind: str, lookback: float = 60.0) -> LanePath:
    """Concatenate the centerlines of ``lanes`` into a :class:`LanePath`."""
    pts, lane_pos, limits = [], [], []
    for k, lid in enumerate(lanes):
        lane = road_map.lanes[lid]
        # successive lanes share their joint point: drop it from all but the first lane
        c = lane.centerline if k == 0 else lane.centerline[1:]
        pts.append(c)
        lane_pos.append(np.full(len(c), k))
        limits.append(np.full(len(c), lane.speed_limit))
    xy = np.concatenate(pts)
    s = arc_length(xy)
    pos = np.concatenate(lane_pos)
    # a lane starts at its joint with the previous lane (the last point of that lane)
    lane_start: dict[int, float] = {}
    for k, lid in enumerate(lanes):
        first = int(np.argmax(pos == k))
        lane_start[lid] = 0.0 if k == 0 else float(s[first - 1])
    # look-back lanes (predecessors), so that followers behind the path start can be located
    back = lanes[0]
    acc = 0.0
    while acc < lookback:
        preds = road_map.lanes[back].predecessors
        if not preds:
            break
        back = preds[0]
        acc += road_map.lanes[back].length
        if back in lane_start:
            break
        lane_start[back] = -acc
    d = np.diff(xy, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    heading = np.concatenate([heading, heading[-1:]])
    hu = np.unwrap(heading)
    ds = np.maximum(np.gradient(s), 1e-6)
    curv = np.gradient(hu) / ds
    # smooth curvature over ~3 m so polyline kinks do not look like tight bends
    kernel = np.ones(7) / 7.0
    curv = np.convolve(np.pad(curv, 3, mode="edge"), kernel, mode="valid")
    return LanePath(lanes=tuple(lanes), xy=xy, s=s, heading=wrap_angle(hu), lane_pos=pos,
                    speed_limit=np.concatenate(limits), curvature=curv, lane_start=lane_start,
                    end_kind=end_kind)


def follow_route(road_map: RoadMap, start_lane: int, route: list[int] | None, min_length: float,
                 rng: np.random.Generator | None = None) -> tuple[list[int], str]:
    """Walk the lane graph from ``start_lane``.

    With a roadblock ``route``, take the successor in the next roadblock of the route; the walk
    ends ``"blocked"`` when the lane has none (a lane change is needed) and ``"exit"`` when the
    route is used up. Without a route, choose among successors with ``rng`` (straight preferred)
    until ``min_length`` is covered.
    """
    lanes = [start_lane]
    length = road_map.lanes[start_lane].length
    rb_index = None
    if route is not None:
        rb = road_map.lanes[start_lane].roadblock
        if rb not in route:
            raise ValueError(f"lane {start_lane} is not on the route")
        rb_index = route.index(rb)
    while True:
        lane = road_map.lanes[lanes[-1]]
        succ = [s for s in lane.successors if s not in lanes]
        if route is not None:
            if rb_index + 1 >= len(route):
                return lanes, "exit"
            nxt = route[rb_index + 1]
            succ = [s for s in succ if road_map.lanes[s].roadblock == nxt]
            if not succ:
                return lanes, "blocked"
            rb_index += 1
            choice = succ[0]
        else:
            if length >= min_length:
                return lanes, "exit"
            succ = [s for s in succ if road_map.lanes[s].successors or road_map.lanes[s].is_connector]
            if not succ:
                return lanes, "exit"
            if len(succ) == 1 or rng is None:
                choice = succ[0]
            else:
                w = np.array([3.0 if road_map.lanes[s].turn == TurnKind.STRAIGHT else 1.0 for s in succ])
                choice = succ[int(rng.choice(len(succ), p=w / w.sum()))]
        lanes.append(choice)
        length += road_map.lanes[choice].length


def random_route(road_map: RoadMap, start_lane: int, min_length: float, rng: np.random.Generator,
                 turn: TurnKind | None = None) -> list[int]:
    """A roadblock route of at least ``min_length`` from ``start_lane``.

    ``turn`` forces the manoeuvre at the first junction (LEFT/RIGHT/STRAIGHT) when possible; the
    turn is taken through any lane of the roadblock, so the start lane may need a lane change.
    """
    route = [road_map.lanes[start_lane].roadblock]
    length = road_map.lanes[start_lane].length
    rb = route[0]
    first = True
    while length < min_length:
        # from the start lane itself first (no lane change needed), later from any lane of the block
        lanes = [start_lane] if rb == route[0] and turn is None else road_map.roadblocks[rb].lanes
        conns = [c for lid in lanes for c in road_map.lanes[lid].successors]
        conns = [c for c in conns if road_map.lanes[c].roadblock not in route]
        if not conns:
            break
        if road_map.roadblocks[rb].is_connector:
            nxt = road_map.lanes[conns[0]].roadblock
        else:
            opts = sorted({road_map.lanes[c].roadblock for c in conns})
            kinds = {road_map.lanes[road_map.roadblocks[o].lanes[0]].turn for o in opts}
            if first and turn is not None and turn in kinds:
                opts = [o for o in opts if road_map.lanes[road_map.roadblocks[o].lanes[0]].turn == turn]
            first = False if not road_map.roadblocks[rb].is_connector else first
            w = np.array([3.0 if road_map.lanes[road_map.roadblocks[o].lanes[0]].turn == TurnKind.STRAIGHT
                          else 1.0 for o in opts])
            nxt = opts[int(rng.choice(len(opts), p=w / w.sum()))]
        route.append(nxt)
        length += road_map.lanes[road_map.roadblocks[nxt].lanes[0]].length
        rb = nxt
    return route


def lane_for_route(road_map: RoadMap, rb: int, route: list[int], prefer: int | None = None) -> list[int]:
    """Lanes of roadblock ``rb`` from which the route continues without a lane change (prefer first)."""
    idx = route.index(rb)
    if idx + 1 >= len(route):
        return list(road_map.roadblocks[rb].lanes)
    nxt = route[idx + 1]
    ok = [lid for lid in road_map.roadblocks[rb].lanes
          if any(road_map.lanes[s].roadblock == nxt for s in road_map.lanes[lid].successors)]
    if prefer in ok:
        ok.remove(prefer)
        ok.insert(0, prefer)
    return ok
