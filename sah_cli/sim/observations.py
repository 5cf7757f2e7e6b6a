"""Closed-loop observations: what the other road users do while the ego is simulated.

Three worlds, picked by name through :func:`build_observation`:

``nonreactive``
    Log replay: at iteration ``k`` the valid objects of the log at index ``HISTORY_STEPS + k``.
``reactive``
    nuPlan's IDM agents (pdm_nuplan_facts.md B.5): every vehicle present at t = 0 becomes an agent
    that follows lane centerlines with IDM and reacts to the ego, to the other agents, to the
    log-replayed objects and to red lights. Pedestrians, bicycles and static objects are replayed
    from the log (open loop); scripted pedestrians start when the ego comes close.
``interplan``
    interPlan's IDM modified agents (interplan_facts.md §3.1): the same agents, plus the per-agent
    behaviours (ASSERTIVE / CAUTIOUS / MIXED / DEFAULT) towards the ego's 3 s constant-velocity
    footprint ("ego_expanded").

Parked obstacle vehicles (``Behavior.STOPPED``) never move in either IDM world.

The IDM step is vectorised over agents: every agent has a path polyline resampled at 1 m (padded
``[N, P]`` arrays), a progress ``s`` and a speed ``v``. The lead search linearises every candidate
object's points onto a look-ahead window of each agent path in one batched computation; a
per-agent oriented-box prefilter keeps the candidate pairs few.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import shapely

from sah_cli.geometry import Array, box_corners, project_points, wrap_angle
from sah_cli.map.model import RoadMap
from sah_cli.scenario.paths import LanePath, build_path, follow_route
from sah_cli.scenario.scenario import HISTORY_STEPS, Scenario
from sah_cli.sim.types import PACIFICA, AgentFrame, VehicleParameters
from sah_cli.types import AgentType, Behavior, LaneType, LightState, StateIdx


class Observation(Protocol):
    """The world around the ego during a closed-loop run.

    ``initialize`` once per scenario; then, per iteration ``k``, ``observe`` returns every object
    at ``k`` and ``advance`` moves the world to ``k + 1`` given the ego state ``[S]`` (rear axle)
    and the light states ``{group: LightState}`` at ``k``.
    """

    name: str

    def initialize(self, scenario: Scenario) -> None: ...

    def observe(self) -> AgentFrame: ...

    def advance(self, ego_state: np.ndarray, light_states: dict[int, int]) -> None: ...


@dataclass(frozen=True)
class IDMConfig:
    """IDM agent parameters (nuPlan ``idm_agents_observation.yaml``) and this module's search settings."""

    target_velocity: float = 10.0  # desired speed where the lane has no limit [m/s]
    min_gap: float = 1.0  # IDM s0 [m]
    headway: float = 1.5  # IDM T [s]
    accel_max: float = 1.0  # IDM a, also the upper acceleration clip [m/s^2]
    decel_max: float = 2.0  # IDM b, also the lower acceleration clip [m/s^2]
    exponent: float = 4.0  # IDM delta
    radius: float = 100.0  # agents farther than this from the ego are removed for good [m]
    lookahead: float = 80.0  # lead search range ahead of the front bumper [m]
    path_spacing: float = 1.0  # resampling of the agent paths [m]
    min_path_ahead: float = 20.0  # extend a path once less than lookahead + this remains [m]
    expanded_horizon: float = 3.0  # interPlan's ego_expanded constant-velocity horizon [s]


# ---------------------------------------------------------------------------- kernels
def idm_acceleration(v: Array, v_target: Array, gap: Array, v_lead: Array, cfg: IDMConfig) -> Array:
    """IDM acceleration (Treiber et al. 2000), clipped to ``[-decel_max, accel_max]``.

    Args:
        v, v_target, gap, v_lead: ``[N]`` speed [m/s], desired speed [m/s], bumper-to-bumper gap
            to the lead (``inf``: free road) [m] and the lead's speed along the path [m/s].
    Returns:
        ``[N]`` acceleration [m/s^2].
    """
    a, b = cfg.accel_max, cfg.decel_max
    # s* = s0 + max(0, v T + v dv / (2 sqrt(a b)))
    s_star = cfg.min_gap + np.maximum(v * cfg.headway + v * (v - v_lead) / (2.0 * np.sqrt(a * b)), 0.0)
    free = (v / np.maximum(v_target, 0.1)) ** cfg.exponent
    interaction = (s_star / np.maximum(gap, 1e-3)) ** 2
    return np.clip(a * (1.0 - free - interaction), -b, a)


def candidate_pairs(win_x: Array, win_y: Array, centres: Array, radii: Array, half_width: Array,
                    stride: int = 8) -> np.ndarray:
    """Coarse prefilter: objects whose centre lies near the oriented bounding box of a path window.

    The box is the extent of every ``stride``-th window vertex in the frame of the window chord;
    the margin covers the object radius, the agent half width and the sampling.

    Args:
        win_x, win_y: ``[N, K]`` window points of every agent path.
        centres: ``[M, 2]`` object centres; radii: ``[M]`` their enclosing radii [m].
        half_width: ``[N]`` agent half widths [m].
    Returns:
        ``[N, M]`` bool, True where object ``m`` may touch the corridor of agent ``n``.
    """
    k = win_x.shape[1]
    sub = np.r_[0:k - 1:stride, k - 1]
    sx, sy = win_x[:, sub], win_y[:, sub]
    x0, y0 = sx[:, :1], sy[:, :1]
    ux, uy = sx[:, -1:] - x0, sy[:, -1:] - y0
    norm = np.hypot(ux, uy)
    # a window shorter than a metre (at the path end) keeps an axis-aligned frame
    long = norm > 1.0
    ux = np.where(long, ux / np.maximum(norm, 1e-9), 1.0)
    uy = np.where(long, uy / np.maximum(norm, 1e-9), 0.0)
    dx, dy = sx - x0, sy - y0
    along, across = dx * ux + dy * uy, dy * ux - dx * uy  # Shape: (N, K / stride)
    dx, dy = centres[None, :, 0] - x0, centres[None, :, 1] - y0
    a, c = dx * ux + dy * uy, dy * ux - dx * uy  # Shape: (N, M)
    m = radii[None, :] + (half_width[:, None] + 0.5 + 0.15 * stride)
    return ((a >= along.min(1, keepdims=True) - m) & (a <= along.max(1, keepdims=True) + m)
            & (c >= across.min(1, keepdims=True) - m) & (c <= across.max(1, keepdims=True) + m))


def lead_search(win_x: Array, win_y: Array, win_tx: Array, win_ty: Array, win_s: Array, spacing: float,
                s_front: Array, half_width: Array, points: Array, velocity: Array, candidate: np.ndarray,
                lookahead: float, stride: int = 4) -> tuple[Array, Array, np.ndarray]:
    """Nearest object in each agent's corridor (its path ahead buffered by half its width).

    Every candidate object's points are put in path coordinates (arc length, lateral) by
    linearising the path at the (``stride``-subsampled) vertex nearest to the object centre, then
    once more at each point's own vertex; the object occupies the resulting (s, lateral) rectangle.

    Args:
        win_x, win_y, win_tx, win_ty, win_s: ``[N, K]`` window vertices, unit tangents and arc
            lengths (uniform ``spacing``, the last vertex repeated past the path end).
        s_front: ``[N]`` front-bumper arc length; half_width: ``[N]`` [m].
        points: ``[M, P, 2]`` object outline points; velocity: ``[M, 2]`` global velocities.
        candidate: ``[N, M]`` pairs to test.
    Returns:
        (gap ``[N]`` [m] (``inf``: none), lead speed along the path ``[N]`` [m/s], lead object
        index ``[N]`` (-1: none)).
    """
    n, m = candidate.shape
    gap = np.full(n, np.inf)
    ii, jj = np.nonzero(candidate)
    if len(ii) == 0:
        return gap, np.zeros(n), np.full(n, -1, np.int64)
    pts = points[jj]  # Shape: (Q, P, 2)
    px, py = pts[..., 0], pts[..., 1]
    cx, cy = px.mean(1), py.mean(1)
    wx, wy = win_x[ii, ::stride], win_y[ii, ::stride]  # Shape: (Q, K / stride)
    k = np.argmin((wx - cx[:, None]) ** 2 + (wy - cy[:, None]) ** 2, axis=1) * stride
    tx, ty = win_tx[ii, k], win_ty[ii, k]
    s = (win_s[ii, k][:, None] + (px - win_x[ii, k][:, None]) * tx[:, None]
         + (py - win_y[ii, k][:, None]) * ty[:, None])
    # second pass: each point linearised at its own nearest vertex
    kp = np.clip(np.rint((s - win_s[ii, :1]) / spacing), 0, win_x.shape[1] - 1).astype(np.int64)
    r = ii[:, None]
    ox, oy, otx, oty = win_x[r, kp], win_y[r, kp], win_tx[r, kp], win_ty[r, kp]
    s = win_s[r, kp] + (px - ox) * otx + (py - oy) * oty
    lat = (py - oy) * otx - (px - ox) * oty
    s_min = s.min(1)
    sf, hw = s_front[ii], half_width[ii]
    hit = (s.max(1) > sf) & (lat.max(1) >= -hw) & (lat.min(1) <= hw) & (s_min < sf + lookahead)
    if not hit.any():
        return gap, np.zeros(n), np.full(n, -1, np.int64)
    ii, jj, g = ii[hit], jj[hit], np.maximum(s_min[hit] - sf[hit], 0.0)
    v = velocity[jj, 0] * tx[hit] + velocity[jj, 1] * ty[hit]
    # per agent, the hit with the smallest gap
    order = np.lexsort((g, ii))
    first = order[np.r_[True, ii[order][1:] != ii[order][:-1]]]
    gap[ii[first]] = g[first]
    v_lead = np.zeros(n)
    v_lead[ii[first]] = v[first]
    lead = np.full(n, -1, np.int64)
    lead[ii[first]] = jj[first]
    return gap, v_lead, lead


_LON = np.array([1.0, 1.0, -1.0, -1.0])  # corner order of geometry.box_corners: FL, FR, RR, RL
_LAT = np.array([1.0, -1.0, -1.0, 1.0])


def _boxes(x: Array, y: Array, c: Array, s: Array, half_length: Array, half_width: Array) -> Array:
    """``[N, 4, 2]`` box corners from centres, heading cosines/sines and half sizes ``[N]``."""
    lon, lat = half_length[:, None] * _LON, half_width[:, None] * _LAT
    out = np.empty((len(x), 4, 2))
    out[..., 0] = x[:, None] + c[:, None] * lon - s[:, None] * lat
    out[..., 1] = y[:, None] + s[:, None] * lon + c[:, None] * lat
    return out


def _overlap_one_many(a: Array, b: Array) -> np.ndarray:
    """Separating-axis test of one rectangle ``[4, 2]`` against many ``[N, 4, 2]`` -> ``[N]``."""
    out = np.ones(len(b), bool)
    for axis in (a[1] - a[0], a[3] - a[0]):
        pa, pb = a @ axis, b @ axis
        out &= ~((pa.max() < pb.min(1)) | (pb.max(1) < pa.min()))
    for e in (b[:, 1] - b[:, 0], b[:, 3] - b[:, 0]):
        pa = a[None, :, 0] * e[:, None, 0] + a[None, :, 1] * e[:, None, 1]
        pb = b[..., 0] * e[:, None, 0] + b[..., 1] * e[:, None, 1]
        out &= ~((pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1)))
    return out


@dataclass(frozen=True)
class _Ego:
    """The ego's geometry at one step: box centre, heading, corners, speed and global velocity."""

    cx: float
    cy: float
    c: float
    s: float
    corners: Array  # [4, 2]
    speed: float  # longitudinal [m/s]
    velocity: Array  # [2] global [m/s]

    @staticmethod
    def of(state: Array, params: VehicleParameters = PACIFICA) -> _Ego:
        yaw = float(state[StateIdx.YAW])
        c, s = np.cos(yaw), np.sin(yaw)
        d = params.rear_axle_to_center
        cx, cy = float(state[StateIdx.X]) + d * c, float(state[StateIdx.Y]) + d * s
        vx, vy = float(state[StateIdx.VX]), float(state[StateIdx.VY])
        corners = _boxes(np.array([cx]), np.array([cy]), np.array([c]), np.array([s]),
                         np.array([params.length / 2.0]), np.array([params.width / 2.0]))[0]
        return _Ego(cx, cy, c, s, corners, vx, np.array([c * vx - s * vy, s * vx + c * vy]))

    def stretched(self, extra: float, params: VehicleParameters = PACIFICA) -> Array:
        """``[4, 2]`` corners of the box stretched forward by ``extra`` metres (rear bumper fixed)."""
        h = extra / 2.0
        return _boxes(np.array([self.cx + h * self.c]), np.array([self.cy + h * self.s]), np.array([self.c]),
                      np.array([self.s]), np.array([params.length / 2.0 + h]), np.array([params.width / 2.0]))[0]


def ego_box(ego_state: Array, params: VehicleParameters = PACIFICA) -> Array:
    """``[4, 2]`` corners of the ego box from a rear-axle state ``[S]``."""
    return _Ego.of(np.asarray(ego_state, dtype=np.float64), params).corners


def _outline(corners: Array) -> Array:
    """``[..., 4, 2]`` corners -> ``[..., 6, 2]`` outline points (the two front corners repeated)."""
    return np.concatenate([corners, corners[..., :2, :]], axis=-2)


# ---------------------------------------------------------------------------- log replay
class LogReplayObservation:
    """``nonreactive``: the log's valid objects at every iteration (scripted pedestrians as logged)."""

    name = "nonreactive"

    def __init__(self, **_ignored: object) -> None:
        # the IDM worlds' parameters are accepted (and unused) so that one config can switch worlds
        self._scenario: Scenario | None = None
        self._iteration = 0

    def initialize(self, scenario: Scenario) -> None:
        self._scenario = scenario
        self._iteration = 0

    def observe(self) -> AgentFrame:
        sc = self._scenario
        t = min(HISTORY_STEPS + self._iteration, sc.num_steps - 1)
        ag = sc.agents
        m = ag.valid[:, t]
        return AgentFrame(ag.ids[m], ag.types[m], ag.size[m], ag.states[m, t])

    def advance(self, ego_state: np.ndarray, light_states: dict[int, int]) -> None:
        self._iteration += 1


# ---------------------------------------------------------------------------- open-loop objects
class _OpenLoop:
    """Log-replayed objects plus scripted pedestrians that start when the ego comes close.

    A scripted pedestrian (finite ``trigger_distance``) waits at the start of its ``ped_path``
    until the ego's distance to it along the ego's route path (the expert driver's measure: the
    projection of the start point minus that of the rear axle) is below the trigger distance at
    iteration ``k``; from ``k + 1`` on it walks the straight path in ``cross_time`` seconds and then
    stays at its end. Pedestrians the log shows walking at t = 0 keep the logged start time.
    """

    def __init__(self, scenario: Scenario, rows: np.ndarray, scripted: np.ndarray, show_waiting: bool) -> None:
        ag = scenario.agents
        self.map = scenario.map
        self.route = list(scenario.route)
        self.dt = scenario.dt
        self.num_steps = scenario.num_steps
        self.show_waiting = show_waiting
        # replayed tracks
        self.rows = rows
        self.ids, self.types, self.size = ag.ids[rows], ag.types[rows], ag.size[rows]
        self.states, self.valid = ag.states[rows], ag.valid[rows]
        # Shape: (R, T, 6, 2) outline points of every replayed object at every log step.
        st = self.states
        self.outline = _outline(box_corners(st[..., 0], st[..., 1], st[..., 2], self.size[:, None, 0],
                                            self.size[:, None, 1]))
        # scripted pedestrians
        self.p_ids, self.p_types, self.p_size = ag.ids[scripted], ag.types[scripted], ag.size[scripted]
        path = ag.ped_path[scripted]
        self.p_start, self.p_end = path[:, :2], path[:, 2:]
        self.p_cross = np.maximum(ag.cross_time[scripted], 1e-3)
        self.p_trigger = ag.trigger_distance[scripted]
        d = self.p_end - self.p_start
        self.p_heading = np.arctan2(d[:, 1], d[:, 0])
        # iteration at which each pedestrian started (nan: waiting); already walking at t = 0 in the log
        self.p_started = np.full(len(self.p_ids), np.nan)
        for m, row in enumerate(np.flatnonzero(scripted)):
            seen = np.flatnonzero(ag.valid[row, : HISTORY_STEPS + 1])
            if len(seen):
                self.p_started[m] = float(seen[0] - HISTORY_STEPS)
        self._paths: dict[int, LanePath | None] = {}
        self.iteration = 0
        self._cache_k = -1
        self._cache: tuple = ()

    def _ped_states(self) -> tuple[np.ndarray, Array]:
        """(visible ``[P]`` bool, states ``[P, 5]``) of the scripted pedestrians now."""
        k = self.iteration
        started = np.isfinite(self.p_started)
        frac = np.clip((k - np.nan_to_num(self.p_started)) * self.dt / self.p_cross, 0.0, 1.0)
        frac = np.where(started, frac, 0.0)
        xy = self.p_start + frac[:, None] * (self.p_end - self.p_start)
        speed = np.where(started & (frac < 1.0), np.hypot(*(self.p_end - self.p_start).T) / self.p_cross, 0.0)
        states = np.column_stack([xy, self.p_heading, speed * np.cos(self.p_heading),
                                  speed * np.sin(self.p_heading)])
        visible = started | self.show_waiting
        return visible, states

    def current(self) -> tuple[np.ndarray, np.ndarray, Array, Array, Array]:
        """(ids, types, size ``[O, 3]``, states ``[O, 5]``, outline ``[O, 6, 2]``) of the objects now."""
        if self._cache_k == self.iteration:
            return self._cache
        t = min(HISTORY_STEPS + self.iteration, self.num_steps - 1)
        m = self.valid[:, t]
        ids, types, size, states, outline = (self.ids[m], self.types[m], self.size[m], self.states[m, t],
                                             self.outline[m, t])
        if len(self.p_ids):
            vis, ps = self._ped_states()
            pc = box_corners(ps[vis, 0], ps[vis, 1], ps[vis, 2], self.p_size[vis, 0], self.p_size[vis, 1])
            ids = np.concatenate([ids, self.p_ids[vis]])
            types = np.concatenate([types, self.p_types[vis]])
            size = np.concatenate([size, self.p_size[vis]])
            states = np.concatenate([states, ps[vis]])
            outline = np.concatenate([outline, _outline(pc)])
        self._cache_k, self._cache = self.iteration, (ids, types, size, states, outline)
        return self._cache

    def _ego_path(self, ego_state: Array) -> LanePath | None:
        """The route path from the ego's current lane (cached per lane), as the expert driver's."""
        lane = self.map.lane_at(ego_state[:2], float(ego_state[StateIdx.YAW]))
        if lane is None:
            return None
        if lane not in self._paths:
            try:
                lanes, kind = follow_route(self.map, lane, self.route, 0.0)
            except ValueError:
                lanes, kind = follow_route(self.map, lane, None, 300.0)
            self._paths[lane] = build_path(self.map, lanes, kind)
        return self._paths[lane]

    def advance(self, ego_state: Array) -> None:
        waiting = np.isnan(self.p_started) & np.isfinite(self.p_trigger)
        if waiting.any():
            path = self._ego_path(ego_state)
            if path is not None:
                pts = np.vstack([ego_state[None, :2], self.p_start[waiting]])
                s, _ = project_points(path.xy, path.s, pts)
                close = s[1:] - s[0] < self.p_trigger[waiting]
                # it appears at its start at the next iteration. The expert's trigger used its path
                # progress, which trails the logged rear axle by about one step, so this matches the log.
                self.p_started[np.flatnonzero(waiting)[close]] = float(self.iteration + 1)
        self.iteration += 1


# ---------------------------------------------------------------------------- agent paths
class _Paths:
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
        self.dead_end = np.zeros(n, bool)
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
        limit = np.array([self.map.lanes[lid].speed_limit for lid in path.lanes])
        limit = np.where(np.isfinite(limit) & (limit > 0), limit, self.cfg.target_velocity)
        self.vlim[i, :n] = limit[path.lane_pos[seg]]
        self.lane[i, :n] = lane_ids
        self.roadblock[i, :n] = [self.map.lanes[lid].roadblock for lid in lane_ids]
        # pad the tail with the last point so that clipped gathers stay on the path end
        for arr in (self.x, self.y, self.tx, self.ty, self.vlim, self.lane, self.roadblock):
            arr[i, n:] = arr[i, n - 1]
        self.npts[i] = n
        self.length[i] = (n - 1) * self.ds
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

    def extend(self, i: int, min_length: float, lights: dict[int, int]) -> None:
        """Append successors until the path is at least ``min_length`` long (or marks a dead end)."""
        lanes = list(self.lanes[i])
        total = sum(self.map.lanes[lid].length for lid in lanes)
        changed = False
        while total < min_length:
            nxt = self.next_lane(i, lanes, lights)
            if nxt is None:
                self.dead_end[i] = True
                break
            lanes.append(nxt)
            total += self.map.lanes[nxt].length
            changed = True
        if changed:
            self.set_lanes(i, lanes)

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


# ---------------------------------------------------------------------------- IDM agents
class IDMObservation:
    """``reactive``: nuPlan's IDM agents (see the module docstring and docs/fidelity.md).

    Args:
        config: IDM and search parameters.
        trigger_pedestrians: start scripted pedestrians when the ego comes close (False: replay
            them as logged).
        show_waiting_pedestrians: observe scripted pedestrians while they wait at their start (the
            log and interPlan hide them until they start).
        seed: seed of the behaviour coin flips (default: the scenario seed).
    """

    name = "reactive"

    def __init__(self, config: IDMConfig | None = None, trigger_pedestrians: bool = True,
                 show_waiting_pedestrians: bool = False, seed: int | None = None) -> None:
        self.cfg = config or IDMConfig()
        self.trigger_pedestrians = trigger_pedestrians
        self.show_waiting = show_waiting_pedestrians
        self.seed = seed
        self._window_k = int(np.ceil((self.cfg.lookahead + 2.0) / self.cfg.path_spacing)) + 1

    # ------------------------------------------------------------------ set-up
    def initialize(self, scenario: Scenario) -> None:
        """Build the agents from the frame at t = 0 (log index ``HISTORY_STEPS``)."""
        cfg, ag = self.cfg, scenario.agents
        self._map = scenario.map
        self._dt = scenario.dt
        self._iteration = 0
        self._rng = np.random.default_rng([int(scenario.seed if self.seed is None else self.seed), 0x1D])
        self._groups = [int(g) for g in scenario.light_groups]
        t0 = HISTORY_STEPS
        ego0 = _Ego.of(scenario.ego[t0])
        lights0 = scenario.light_state_at(t0)

        # 1. Who is what: parked vehicles, IDM candidates, replayed objects, scripted pedestrians.
        vehicle = (ag.types == AgentType.VEHICLE) & ag.valid[:, t0]
        frozen = vehicle & (ag.behavior == Behavior.STOPPED)
        scripted = (ag.types == AgentType.PEDESTRIAN) & np.isfinite(ag.trigger_distance) & self.trigger_pedestrians
        replay = (ag.types != AgentType.VEHICLE) & ~scripted
        fr = np.flatnonzero(frozen)
        self._f_ids, self._f_size = ag.ids[fr], ag.size[fr]
        self._f_states = np.column_stack([ag.states[fr, t0, :3], np.zeros((len(fr), 2))])
        self._f_outline = _outline(box_corners(*self._f_states[:, :3].T, self._f_size[:, 0], self._f_size[:, 1]))
        self._f_alive = np.ones(len(fr), bool)

        # 2. Snap the moving vehicles onto the lane closest in heading; unsnappable ones are replayed.
        snapped = []
        for row in np.flatnonzero(vehicle & ~frozen):
            lane = self._snap_lane(ag.states[row, t0], ag.lanes[row])
            if lane is None:
                replay[row] = True
            else:
                snapped.append((int(row), lane))
        self._open = _OpenLoop(scenario, np.flatnonzero(replay), scripted, self.show_waiting)

        # 3. Paths, progress and speed (NaN speeds become the ego speed, as in nuPlan).
        n = len(snapped)
        rows = np.array([r for r, _ in snapped], np.int64)
        self._ids, self._size = ag.ids[rows], ag.size[rows].reshape(n, 3)
        self._half_length, self._half_width = self._size[:, 0] / 2.0, self._size[:, 1] / 2.0
        self._paths = _Paths(self._map, n, cfg.path_spacing, cfg, {g: k for k, g in enumerate(self._groups)})
        self._s, self._v = np.zeros(n), np.zeros(n)
        for i, (row, lane) in enumerate(snapped):
            logged = list(ag.lanes[row])
            self._paths.preferred[i] = logged[logged.index(lane) + 1:] if lane in logged else logged
            self._paths.set_lanes(i, [lane])
            ln = self._map.lanes[lane]
            st = ag.states[row, t0]
            s_lane, _ = project_points(ln.centerline, ln.s, st[None, :2])
            self._s[i] = float(s_lane[0])
            h = float(np.interp(s_lane[0], ln.s, np.unwrap(ln.headings)))
            v = st[3] * np.cos(h) + st[4] * np.sin(h)
            self._v[i] = max(float(v), 0.0) if np.isfinite(v) else max(ego0.speed, 0.0)
            self._paths.extend(i, self._s[i] + self._needed_ahead()[i], lights0)
        behavior = np.asarray(ag.behavior[rows], np.int64).reshape(n)
        self._behavior = np.where(behavior == Behavior.DEFAULT, int(scenario.agent_behavior), behavior)
        self._alive = np.ones(n, bool)
        self._update_pose()

        # 4. nuPlan's initial filters: overlaps, then the radius around the ego.
        self._drop_overlapping(ego0)
        self._remove_far(ego0)

    def _snap_lane(self, state: Array, logged: tuple[int, ...]) -> int | None:
        """The lane or connector under the agent closest in heading (logged lanes preferred)."""
        if not np.isfinite(state[:3]).all():
            return None
        xy, yaw = state[:2], float(state[2])
        cands = self._map.lanes_containing(xy) or self._map.lanes_near(xy, 2.0)
        best, best_cost = None, np.inf
        for lid in cands:
            lane = self._map.lanes[lid]
            if lane.lane_type == LaneType.BIKE:
                continue
            s, lat = project_points(lane.centerline, lane.s, xy[None])
            dh = abs(float(wrap_angle(np.interp(s[0], lane.s, np.unwrap(lane.headings)) - yaw)))
            cost = dh + 0.2 * abs(float(lat[0])) - (0.3 if lid in logged else 0.0)
            if dh < np.pi / 2 and cost < best_cost:
                best, best_cost = lid, cost
        return best

    def _needed_ahead(self) -> Array:
        """``[N]`` path length an agent needs ahead of its centre [m]."""
        return self.cfg.lookahead + self.cfg.min_path_ahead + self._half_length

    def _drop_overlapping(self, ego: _Ego) -> None:
        """Agents whose snapped box overlaps the ego, a replayed object, a parked vehicle or an
        earlier agent are dropped (nuPlan's IDM agent builder)."""
        corners = self._corners()
        fixed = np.concatenate([ego.corners[None], self._f_outline[:, :4], self._open.current()[4][:, :4]])
        for i in range(len(self._ids)):
            others = np.concatenate([fixed, corners[:i][self._alive[:i]]])
            if _overlap_one_many(corners[i], others).any():
                self._alive[i] = False

    # ------------------------------------------------------------------ per-step helpers
    def _update_pose(self) -> None:
        self._x, self._y, self._tx, self._ty, self._k = self._paths.pose(self._s)

    def _corners(self) -> Array:
        """``[N, 4, 2]`` agent boxes (centre on the path at ``s``, heading along the path)."""
        return _boxes(self._x, self._y, self._tx, self._ty, self._half_length, self._half_width)

    def _remove_far(self, ego: _Ego) -> None:
        r2 = self.cfg.radius**2
        self._alive &= (self._x - ego.cx) ** 2 + (self._y - ego.cy) ** 2 <= r2
        if len(self._f_ids):
            self._f_alive &= (self._f_states[:, 0] - ego.cx) ** 2 + (self._f_states[:, 1] - ego.cy) ** 2 <= r2

    def _ego_objects(self, ego: _Ego) -> tuple[Array, Array]:
        """Outline ``[E, 6, 2]`` and velocity ``[E, 2]`` of the ego entries (nuPlan: the box)."""
        return _outline(ego.corners)[None], ego.velocity[None]

    def _ego_rules(self, ego: _Ego, corners: Array, candidate: np.ndarray) -> None:
        """Hook for interPlan's behaviour rules (edits ``candidate`` in place); nuPlan has none."""

    def _lead_speed_rule(self, lead: np.ndarray, v_lead: Array) -> Array:
        """Hook for interPlan's CAUTIOUS rule on the lead speed."""
        return v_lead

    # ------------------------------------------------------------------ the step
    def advance(self, ego_state: np.ndarray, light_states: dict[int, int]) -> None:
        """Move the world from iteration ``k`` to ``k + 1`` (ego state and lights at ``k``)."""
        ego = _Ego.of(np.asarray(ego_state, dtype=np.float64))
        if len(self._ids):
            self._step_agents(ego, light_states)
        if self.trigger_pedestrians:
            self._open.advance(np.asarray(ego_state, dtype=np.float64))
        else:
            self._open.iteration += 1
        self._iteration += 1
        if len(self._ids):
            # nuPlan: extend the route when less than the needed length remains
            paths = self._paths
            need = self._alive & ~paths.dead_end & (paths.length - self._s < self._needed_ahead())
            for i in np.flatnonzero(need):
                paths.extend(i, self._s[i] + self._needed_ahead()[i] + 40.0, light_states)
            # a path without successors ends at the map edge: the agent leaves the scene there
            self._alive &= ~(paths.dead_end & (self._s >= paths.length))
            self._update_pose()
        self._remove_far(ego)

    def _step_agents(self, ego: _Ego, light_states: dict[int, int]) -> None:
        """One IDM step of every agent: objects, batched lead search, red lights, integration."""
        cfg, paths = self.cfg, self._paths
        n = len(self._ids)
        # 1. Objects: ego entries, the agents (box plus a footprint reaching v * headway ahead
        #    along their own path), parked vehicles, replayed objects and scripted pedestrians.
        corners = self._corners()
        ex, ey, etx, ety, _ = paths.pose(self._s + self._half_length + self._v * cfg.headway)
        hx, hy = -ety * self._half_width, etx * self._half_width
        agent_pts = np.empty((n, 6, 2))
        agent_pts[:, :4] = corners
        agent_pts[:, 4, 0], agent_pts[:, 4, 1] = ex + hx, ey + hy
        agent_pts[:, 5, 0], agent_pts[:, 5, 1] = ex - hx, ey - hy
        e_pts, e_vel = self._ego_objects(ego)
        _, _, _, ol_states, ol_pts = self._open.current()
        points = np.concatenate([e_pts, agent_pts, self._f_outline, ol_pts])
        nf, no, ne = len(self._f_ids), len(ol_pts), len(e_pts)
        velocity = np.concatenate([e_vel, np.column_stack([self._v * self._tx, self._v * self._ty]),
                                   np.zeros((nf, 2)), ol_states[:, 3:5]])
        present = np.concatenate([np.ones(ne, bool), self._alive, self._f_alive, np.ones(no, bool)])

        # 2. Candidate pairs from the window boxes, then the batched lead search.
        s_front = self._s + self._half_length
        wx, wy, wtx, wty, ws = paths.window(s_front - 2.0, self._window_k)
        centres = points.mean(1)
        radii = np.sqrt(((points - centres[:, None]) ** 2).sum(-1).max(1))
        candidate = candidate_pairs(wx, wy, centres, radii, self._half_width)
        candidate &= present[None, :] & self._alive[:, None]
        candidate[np.arange(n), ne + np.arange(n)] = False
        self._ego_rules(ego, corners, candidate)
        gap, v_lead, lead = lead_search(wx, wy, wtx, wty, ws, cfg.path_spacing, s_front, self._half_width,
                                        points, velocity, candidate, cfg.lookahead)
        v_lead = self._lead_speed_rule(lead, v_lead)

        # 3. Red connectors ahead on the path are obstacles at speed 0 (their start is the stop line).
        if self._groups:
            state = np.array([light_states.get(g, LightState.UNKNOWN) for g in self._groups], np.int64)
            red = (paths.stop_col >= 0) & (state[np.maximum(paths.stop_col, 0)] == LightState.RED)
            stop = np.where(red & (paths.stop_s >= s_front[:, None] - 0.1), paths.stop_s, np.inf).min(1)
            stop_gap = np.maximum(stop - s_front, 0.0)
            use_stop = stop_gap < gap
            gap = np.where(use_stop, stop_gap, gap)
            v_lead = np.where(use_stop, 0.0, v_lead)

        # 4. IDM with forward Euler (nuPlan): progress with the current speed, then the speed.
        v_target = paths.vlim.take(paths.flat(self._k))
        acc = idm_acceleration(self._v, v_target, gap, v_lead, cfg)
        alive = self._alive
        self._s = np.where(alive, self._s + self._v * self._dt, self._s)
        self._v = np.where(alive, np.maximum(self._v + acc * self._dt, 0.0), self._v)

    # ------------------------------------------------------------------ output
    def observe(self) -> AgentFrame:
        """Every object now: IDM agents, parked vehicles, replayed objects, started pedestrians."""
        ids, types, size, states, _ = self._open.current()
        parts = [(ids, types, size, states)]
        if len(self._ids):
            a = self._alive
            h = np.arctan2(self._ty[a], self._tx[a])
            v = self._v[a]
            parts.append((self._ids[a], np.full(len(v), AgentType.VEHICLE, np.int64), self._size[a],
                          np.column_stack([self._x[a], self._y[a], h, v * self._tx[a], v * self._ty[a]])))
        if len(self._f_ids):
            f = self._f_alive
            parts.append((self._f_ids[f], np.full(int(f.sum()), AgentType.VEHICLE, np.int64), self._f_size[f],
                          self._f_states[f]))
        ids, types, size, states = (np.concatenate(p) for p in zip(*parts))
        order = np.argsort(ids, kind="stable")
        return AgentFrame(ids[order], types[order], size[order], states[order])


class InterPlanObservation(IDMObservation):
    """``interplan``: interPlan's IDM modified agents with behaviours towards ``ego_expanded``.

    ``ego_expanded`` (the ego box stretched by its speed x 3 s) is an extra obstacle for agent
    ``i`` when:

    - the ego is in the agent's lane: never (the ego box alone counts);
    - the ego is in another lane of the agent's roadblock: not when the ego is behind the agent;
      otherwise ASSERTIVE ignores it, MIXED ignores it on a fresh 50 % coin each step, CAUTIOUS
      and DEFAULT yield to it;
    - the ego is in another roadblock: DEFAULT ignores it, the others keep it unless it already
      overlaps the agent.

    A CAUTIOUS agent whose lead is the ego (box or footprint) takes the ego's speed as 0.
    """

    name = "interplan"

    def initialize(self, scenario: Scenario) -> None:
        self._ego_lane: int | None = None
        super().initialize(scenario)

    def _expanded(self, ego: _Ego) -> Array:
        return ego.stretched(max(ego.speed, 0.0) * self.cfg.expanded_horizon)

    def _ego_objects(self, ego: _Ego) -> tuple[Array, Array]:
        boxes = np.stack([ego.corners, self._expanded(ego)])
        return _outline(boxes), np.stack([ego.velocity, ego.velocity])

    def _lane_of_ego(self, ego: _Ego) -> int | None:
        """The ego's lane: kept while the box centre stays in the previous lane's polygon."""
        prev = self._ego_lane
        if prev is None or not shapely.contains_xy(self._map.lanes[prev].polygon, ego.cx, ego.cy):
            self._ego_lane = self._map.lane_at(np.array([ego.cx, ego.cy]), float(np.arctan2(ego.s, ego.c)))
        return self._ego_lane

    def _ego_rules(self, ego: _Ego, corners: Array, candidate: np.ndarray) -> None:
        n = len(self._ids)
        coin = self._rng.random(n) < 0.5  # drawn every step for every agent: runs are reproducible
        paths = self._paths
        flat = paths.flat(self._k)
        ego_lane = self._lane_of_ego(ego)
        if ego_lane is None:
            same_lane = same_rb = np.zeros(n, bool)
        else:
            same_lane = paths.lane.take(flat) == ego_lane
            same_rb = ~same_lane & (paths.roadblock.take(flat) == self._map.lanes[ego_lane].roadblock)
        other = ~same_lane & ~same_rb
        b = self._behavior
        behind = (ego.cx - self._x) * self._tx + (ego.cy - self._y) * self._ty < 0.0
        yields = (b == Behavior.CAUTIOUS) | (b == Behavior.DEFAULT) | ((b == Behavior.MIXED) & coin)
        keep = (same_rb & ~behind & yields) | (other & (b != Behavior.DEFAULT))
        check = np.flatnonzero(keep & other & candidate[:, 1])
        if len(check):
            keep[check] &= ~_overlap_one_many(self._expanded(ego), corners[check])
        candidate[:, 1] &= keep

    def _lead_speed_rule(self, lead: np.ndarray, v_lead: Array) -> Array:
        return np.where((self._behavior == Behavior.CAUTIOUS) & (lead >= 0) & (lead <= 1), 0.0, v_lead)


# ---------------------------------------------------------------------------- registry
OBSERVATIONS: dict[str, type] = {
    "nonreactive": LogReplayObservation,
    "reactive": IDMObservation,
    "interplan": InterPlanObservation,
}


def build_observation(name: str, **params) -> Observation:
    """The observation called ``name`` (``nonreactive`` | ``reactive`` | ``interplan``).

    ``params`` go to the constructor of the IDM worlds: ``config`` (an :class:`IDMConfig` or a
    dict of its fields), ``trigger_pedestrians``, ``show_waiting_pedestrians`` and ``seed``.

    Raises:
        ValueError: unknown name (listing the valid ones).
    """
    if name not in OBSERVATIONS:
        raise ValueError(f"unknown observation '{name}'; valid observations: {', '.join(OBSERVATIONS)}")
    if isinstance(params.get("config"), dict):
        params = {**params, "config": IDMConfig(**params["config"])}
    return OBSERVATIONS[name](**params)
