"""The paths of the IDM agents (:mod:`sah_cli.sim.observations`): every agent's lane sequence
resampled at a fixed spacing into padded ``[N, P]`` arrays, extended lane by lane (the turn at a
junction follows the lights) as the agent drives on, with poses and look-ahead windows read off
by arc length.
"""

from __future__ import annotations

import numpy as np

from sah_cli.geometry import Array, wrap_angle
from sah_cli.map.model import RoadMap
from sah_cli.scenario.paths import build_path
from sah_cli.sim.idm import IDMConfig
from sah_cli.types import LaneType, LightState


class AgentPaths:
    """Per-agent lane paths resampled at ``spacing``, padded into ``[N, capacity]`` arrays."""

    def __init__(self, road_map: RoadMap, n: int, spacing: float, cfg: IDMConfig,
                 group_col: dict[int, int]) -> None:
        self.map = road_map
        self.ds = spacing
        self.cfg = cfg
        self.group_col = group_col
        self.lanes: list[list[int]] = [[] for _ in range(n)]
        self.preferred: list[list[int]] = [[] for _ in range(n)]
        cap = 64
        self.x, self.y = np.zeros((n, cap)), np.zeros((n, cap))
        self.tx, self.ty = np.ones((n, cap)), np.zeros((n, cap))
        self.vlim = np.full((n, cap), cfg.target_velocity)
        self.lane = np.zeros((n, cap), np.int64)
        self.roadblock = np.zeros((n, cap), np.int64)
        self.npts = np.full(n, 2, np.int64)
        self.length = np.full(n, spacing)
        self.stop_s = np.full((n, 1), np.inf)
        self.stop_col = np.full((n, 1), -1, np.int64)
        self.dead_end = np.zeros(n, bool)  # route planning found no successor to append
        self.at_edge = np.zeros(n, bool)  # the path's last lane has no successor: it ends at the map edge
        self._curv: dict[int, float] = {}

    @property
    def capacity(self) -> int:
        return self.x.shape[1]

    def _grow(self, cap: int) -> None:
        def pad(a: np.ndarray, fill) -> np.ndarray:
            out = np.full((a.shape[0], cap), fill, dtype=a.dtype)
            out[:, : a.shape[1]] = a
            return out

        self.x, self.y = pad(self.x, 0.0), pad(self.y, 0.0)
        self.tx, self.ty = pad(self.tx, 1.0), pad(self.ty, 0.0)
        self.vlim = pad(self.vlim, self.cfg.target_velocity)
        self.lane, self.roadblock = pad(self.lane, 0), pad(self.roadblock, 0)

    def set_lanes(self, i: int, lanes: list[int]) -> None:
        """Rebuild the path row ``i`` from a lane sequence (arc length 0 = start of ``lanes[0]``)."""
        self.lanes[i] = list(lanes)
        path = build_path(self.map, lanes, "exit", lookback=0.0)
        n = max(int(np.floor(path.length / self.ds)) + 1, 2)
        q = np.arange(n) * self.ds
        x, y = np.interp(q, path.s, path.xy[:, 0]), np.interp(q, path.s, path.xy[:, 1])
        hu = np.interp(q, path.s, path.heading_unwrapped)
        seg = np.clip(np.searchsorted(path.s, q, side="right") - 1, 0, len(path.s) - 1)
        lane_ids = np.asarray(path.lanes, np.int64)[path.lane_pos[seg]]
        if n > self.capacity:
            self._grow(max(n, 2 * self.capacity))
        self.x[i, :n], self.y[i, :n] = x, y
        self.tx[i, :n], self.ty[i, :n] = np.cos(hu), np.sin(hu)
        limit = np.array([self.lane_limit(lid) for lid in path.lanes])
        self.vlim[i, :n] = limit[path.lane_pos[seg]]
        self.lane[i, :n] = lane_ids
        self.roadblock[i, :n] = [self.map.lanes[lid].roadblock for lid in lane_ids]
        # pad the tail with the last point so that clipped gathers stay on the path end
        for arr in (self.x, self.y, self.tx, self.ty, self.vlim, self.lane, self.roadblock):
            arr[i, n:] = arr[i, n - 1]
        self.npts[i] = n
        self.length[i] = (n - 1) * self.ds
        self.at_edge[i] = not any(s in self.map.lanes and self.map.lanes[s].lane_type != LaneType.BIKE
                                  for s in self.map.lanes[lanes[-1]].successors)
        stops = [(path.lane_start[lid], self.group_col[self.map.lanes[lid].light_group]) for lid in path.lanes
                 if self.map.lanes[lid].light_group in self.group_col]
        if len(stops) > self.stop_s.shape[1]:
            extra = len(stops) - self.stop_s.shape[1]
            self.stop_s = np.pad(self.stop_s, ((0, 0), (0, extra)), constant_values=np.inf)
            self.stop_col = np.pad(self.stop_col, ((0, 0), (0, extra)), constant_values=-1)
        self.stop_s[i], self.stop_col[i] = np.inf, -1
        for c, (s0, col) in enumerate(stops):
            self.stop_s[i, c], self.stop_col[i, c] = s0, col

    def _curvature(self, lid: int) -> float:
        """Mean absolute curvature of a lane (total heading change / length) [1/m]."""
        if lid not in self._curv:
            lane = self.map.lanes[lid]
            self._curv[lid] = abs(float(wrap_angle(lane.headings[-1] - lane.headings[0]))) / max(lane.length, 1.0)
        return self._curv[lid]

    def next_lane(self, i: int, lanes: list[int], lights: dict[int, int]) -> int | None:
        """The successor to append after ``lanes``: agent ``i``'s logged route first, else nuPlan's
        rule (lowest curvature among unsignalised and green connectors; any successor if all are red)."""
        succ = [s for s in self.map.lanes[lanes[-1]].successors
                if s in self.map.lanes and s not in lanes and self.map.lanes[s].lane_type != LaneType.BIKE]
        if not succ:
            return None
        pref = [p for p in self.preferred[i] if p not in lanes and p in self.map.lanes]
        for p in pref:
            if p in succ:
                return p
        pref_rb = {self.map.lanes[p].roadblock for p in pref}
        same_rb = [s for s in succ if self.map.lanes[s].roadblock in pref_rb]
        if same_rb:
            return same_rb[0]

        def allowed(lid: int) -> bool:
            g = self.map.lanes[lid].light_group
            return g is None or lights.get(g, LightState.UNKNOWN) == LightState.GREEN

        options = [s for s in succ if allowed(s)] or succ
        return min(options, key=lambda s: (self._curvature(s), s))

    def lane_limit(self, lid: int) -> float:
        """A lane's speed limit, ``cfg.target_velocity`` where it has none [m/s]."""
        limit = self.map.lanes[lid].speed_limit
        return float(limit) if np.isfinite(limit) and limit > 0 else self.cfg.target_velocity

    def end_limit(self) -> Array:
        """``[N]`` speed limit of the last lane of every path: nuPlan's IDM target speed [m/s]."""
        return self.vlim[np.arange(len(self.npts)), self.npts - 1]

    def extend(self, i: int, s: float, lights: dict[int, int]) -> None:
        """nuPlan's route planning of agent ``i`` at progress ``s``: while less than
        ``min_path_ahead + v_target * headway`` of path remains (``v_target``: the last lane's
        limit), append one successor lane; a lane without successors marks a dead end."""
        lanes = list(self.lanes[i])
        total = float(self.length[i])  # the resampled length, as needs_extension measures it
        changed = False
        while total - s < self.cfg.min_path_ahead + self.lane_limit(lanes[-1]) * self.cfg.headway:
            nxt = self.next_lane(i, lanes, lights)
            if nxt is None:
                self.dead_end[i] = True
                break
            lanes.append(nxt)
            total += self.map.lanes[nxt].length
            changed = True
        if changed:
            self.set_lanes(i, lanes)

    def needs_extension(self, s: Array) -> np.ndarray:
        """``[N]`` paths with less than nuPlan's minimum ahead of progress ``s`` ``[N]`` (dead ends excluded)."""
        return ~self.dead_end & (self.length - s < self.cfg.min_path_ahead + self.end_limit() * self.cfg.headway)

    # ------------------------------------------------------------------ batched queries
    def flat(self, idx: np.ndarray) -> np.ndarray:
        """Flat indices into the ``[N, capacity]`` arrays of per-agent vertex indices ``[N, ...]``."""
        rows = np.arange(len(self.npts)) * self.capacity
        return rows.reshape((-1,) + (1,) * (idx.ndim - 1)) + idx

    def pose(self, s: Array) -> tuple[Array, Array, Array, Array, np.ndarray]:
        """(x, y, unit tangent x, y, nearest vertex) ``[N]`` at arc lengths ``s`` ``[N]`` (clipped)."""
        f = np.clip(s / self.ds, 0.0, self.npts - 1.0)
        k = np.minimum(f.astype(np.int64), self.npts - 2)
        u = f - k
        flat = self.flat(k)
        x0, y0 = self.x.take(flat), self.y.take(flat)
        x = x0 + (self.x.take(flat + 1) - x0) * u
        y = y0 + (self.y.take(flat + 1) - y0) * u
        tx0, ty0 = self.tx.take(flat), self.ty.take(flat)
        tx = tx0 + (self.tx.take(flat + 1) - tx0) * u
        ty = ty0 + (self.ty.take(flat + 1) - ty0) * u
        norm = np.maximum(np.hypot(tx, ty), 1e-9)
        return x, y, tx / norm, ty / norm, k + (u > 0.5)

    def window(self, s_start: Array, k: int) -> tuple[Array, Array, Array, Array, Array]:
        """``k`` vertices from ``s_start`` ``[N]`` on (the path end repeated): x, y, tx, ty, s ``[N, k]``."""
        k0 = np.maximum(np.floor(s_start / self.ds).astype(np.int64), 0)
        idx = np.minimum(k0[:, None] + np.arange(k), (self.npts - 1)[:, None])
        flat = self.flat(idx)
        return self.x.take(flat), self.y.take(flat), self.tx.take(flat), self.ty.take(flat), idx * self.ds
