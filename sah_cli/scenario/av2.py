"""Argoverse 2 sensor-log adapter: a log folder becomes a :class:`Scenario` on its real HD map.

A log folder ``<log_id>/`` holds ``city_SE3_egovehicle.feather`` (ego poses in the city frame,
about 200 Hz), ``annotations.feather`` or ``annotations_with_ego.feather`` (3D cuboids at 10 Hz in
the ego frame of each sweep) and ``map/log_map_archive_*.json`` (see :mod:`sah_cli.map.av2`).

Conversion (every assumption is listed in docs/fidelity.md):

- **Time axis.** t = 0 of the log is the first instant covered by both the poses and the
  annotations; states are sampled every 0.1 s from there. The first 2 s are the history, the rest
  is the expert log; the duration is what the log covers after the history, rounded down to 0.1 s
  (a 10 ms tolerance absorbs the sweep-timing jitter, so 156 sweeps make 15.5 s).
- **Ego.** The AV2 ego-vehicle frame has its origin at the centre of the rear axle, x forward, so
  the pose is used as the rear-axle state as it is (roll, pitch and z dropped). Position, heading,
  their rates and accelerations come from a Gaussian-weighted local quadratic fit of the raw poses
  around each 0.1 s sample (sigma :data:`EGO_SMOOTH_S`); velocities and accelerations are rotated
  into the body frame; the steering angle is the kinematic-bicycle angle of the Pacifica
  wheelbase, regularised at low speed.
- **Agents.** Every annotated object except the ``EGO_VEHICLE`` rows, transformed to the city frame
  with the ego pose of its sweep, interpolated onto the 0.1 s grid. A track is valid at a step that
  lies between two of its sweeps at most :data:`MAX_GAP_S` apart, or within :data:`END_TOL_S` of
  one. Velocities are the slope of a Gaussian-weighted local linear fit of the positions (a
  smoothed finite difference). Static categories (cones, barrels, bollards, signs) are held at
  their median pose with zero velocity (behaviour STOPPED). Vehicles that never move (under 1 m
  and 0.5 m/s over the log: parked) keep their logged poses and get behaviour STOPPED.
- **Route.** The logged ego path is matched to vehicle/bus lanes by a Viterbi search (lateral
  offset and heading error per sample, lane-graph transitions); the route is the roadblock sequence
  of the matched lanes from t = 0, gaps bridged through the roadblock graph. The goal is the
  logged final pose, the goal lanes the lanes of the final roadblock. Vehicles get their matched
  lane sequences too (for reactive agents).
- **No traffic lights** (the dataset has none): no light groups.
"""

from __future__ import annotations

import math
from pathlib import Path

import networkx as nx
import numpy as np
import pandas as pd
import shapely
from shapely.strtree import STRtree

from sah_cli.geometry import Array, project_points, wrap_angle
from sah_cli.map.av2 import SpeedLimitSpec, city_code, city_name, find_map_file, load_av2_map, map_speed_limit
from sah_cli.map.model import RoadMap
from sah_cli.scenario.scenario import DT, HISTORY_STEPS, AgentTracks, Scenario
from sah_cli.sim.types import PACIFICA
from sah_cli.types import AgentType, Behavior, LaneType, SahError, StateIdx

EGO_POSES = "city_SE3_egovehicle.feather"
ANNOTATIONS = "annotations.feather"
ANNOTATIONS_WITH_EGO = "annotations_with_ego.feather"
EGO_CATEGORY = "EGO_VEHICLE"
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
ANNOTATION_COLUMNS = ("timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m",
                      "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")

EGO_SMOOTH_S = 0.15  # [s] sigma of the ego pose fit
AGENT_SMOOTH_S = 0.15  # [s] sigma of the agent velocity fit
MAX_GAP_S = 0.35  # [s] longest gap between two sweeps of a track that is interpolated over
END_TOL_S = 0.05  # [s] a step this close to a sweep of a track is valid
MAX_POSE_GAP_S = 0.25  # [s] longest gap between two ego poses inside the log
COVER_TOL_S = 0.01  # [s] timing jitter tolerated at the end of the log
POSE_TOL_S = 0.005  # [s] an ego pose this close to a sweep is used for it as is
STEER_LIMIT = 0.7  # [rad]
PARKED_MAX_MOVE = 1.0  # [m] a vehicle that moves less than this over the log, and is never faster
PARKED_MAX_SPEED = 0.5  # [m/s] than this, is STOPPED (parked)
LICENSE = "Argoverse 2 data (c) 2022 Argo AI, LLC, CC BY-NC-SA 4.0"

#: Argoverse 2 annotation categories -> agent types (anything else: GENERIC_OBJECT).
CATEGORY_TYPES: dict[str, AgentType] = {
    **{c: AgentType.VEHICLE for c in (
        "REGULAR_VEHICLE", "LARGE_VEHICLE", "BUS", "BOX_TRUCK", "TRUCK", "TRUCK_CAB", "VEHICULAR_TRAILER",
        "ARTICULATED_BUS", "SCHOOL_BUS", "RAILED_VEHICLE")},
    **{c: AgentType.BICYCLE for c in (
        "BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELED_RIDER")},
    **{c: AgentType.PEDESTRIAN for c in (
        "PEDESTRIAN", "WHEELCHAIR", "STROLLER", "DOG", "ANIMAL", "OFFICIAL_SIGNALER")},
    "CONSTRUCTION_CONE": AgentType.TRAFFIC_CONE,
    "CONSTRUCTION_BARREL": AgentType.BARRIER,
    "BOLLARD": AgentType.BARRIER,
    "MESSAGE_BOARD_TRAILER": AgentType.CZONE_SIGN,
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": AgentType.CZONE_SIGN,
    "TRAFFIC_LIGHT_TRAILER": AgentType.CZONE_SIGN,
    "SIGN": AgentType.GENERIC_OBJECT,
    "STOP_SIGN": AgentType.GENERIC_OBJECT,
}
STATIC_TYPES = frozenset({AgentType.TRAFFIC_CONE, AgentType.BARRIER, AgentType.CZONE_SIGN, AgentType.GENERIC_OBJECT})


# ---------------------------------------------------------------------------- file reading
def _one_line(e: BaseException) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


def _read_feather(path: Path, columns: tuple[str, ...]) -> pd.DataFrame:
    if not path.is_file():
        raise SahError(f"{path}: missing file")
    try:
        df = pd.read_feather(path)
    except Exception as e:  # pyarrow raises many kinds for a damaged file
        raise SahError(f"{path}: cannot read the Arrow/feather file ({_one_line(e)})") from None
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise SahError(f"{path}: missing column(s) {', '.join(missing)}")
    for c in columns:
        if c in ("track_uuid", "category"):
            continue
        try:
            df[c] = pd.to_numeric(df[c], errors="raise")
        except (TypeError, ValueError):
            raise SahError(f"{path}: column {c} is not numeric") from None
        if c != "timestamp_ns" and not np.isfinite(df[c].to_numpy(dtype=np.float64)).all():
            raise SahError(f"{path}: column {c} has missing or non-finite values")
    return df


def _rotations(q: np.ndarray, path: Path) -> np.ndarray:
    """Rotation matrices ``[N, 3, 3]`` of quaternions ``[N, 4]`` (w, x, y, z), normalised."""
    norm = np.linalg.norm(q, axis=1)
    if (norm < 1e-9).any():
        raise SahError(f"{path}: zero quaternion in row {int(np.argmax(norm < 1e-9))}")
    w, x, y, z = (q / norm[:, None]).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


# ---------------------------------------------------------------------------- smoothing
def local_poly_fit(t_obs: Array, y_obs: Array, t_eval: Array, sigma: float, degree: int) -> Array:
    """Gaussian-weighted local polynomial fit (a Savitzky-Golay filter for uneven samples).

    Args:
        t_obs: ``[N]`` sample times; y_obs: ``[N, C]`` values; t_eval: ``[E]`` times to evaluate at.
        sigma: kernel width [s] (samples beyond 3 sigma are ignored); degree: 1 or 2.
    Returns:
        ``[E, degree + 1, C]``: the fitted value and its first (and second) time derivatives. A
        small ridge on the derivative terms makes them 0 where the data cannot determine them.
    """
    t_obs = np.asarray(t_obs, dtype=np.float64)
    y_obs = np.asarray(y_obs, dtype=np.float64).reshape(len(t_obs), -1)
    t_eval = np.asarray(t_eval, dtype=np.float64)
    u = (t_obs[None, :] - t_eval[:, None]) / sigma  # Shape: (E, N) scaled time offsets.
    w = np.exp(-0.5 * u**2) * (np.abs(u) <= 3.0)
    powers = np.stack([u**k for k in range(degree + 1)], -1)  # Shape: (E, N, D).
    a = np.einsum("en,eni,enj->eij", w, powers, powers)
    b = np.einsum("en,eni,nc->eic", w, powers, y_obs)
    ridge = 1e-6 * np.maximum(w.sum(1), 1e-12)
    for k in range(1, degree + 1):
        a[:, k, k] += ridge
    a[:, 0, 0] += 1e-12
    coef = np.linalg.solve(a, b)  # Shape: (E, D, C) in units of sigma.
    scale = np.array([math.factorial(k) / sigma**k for k in range(degree + 1)])
    return coef * scale[None, :, None]


# ---------------------------------------------------------------------------- lane matching
class LaneMatcher:
    """Matches paths (x, y, heading samples) to vehicle/bus lanes of a map with a Viterbi search."""

    MAX_HEADING = math.radians(60.0)
    NEAR = 1.0  # [m] lanes this close count when no lane contains the point

    def __init__(self, road_map: RoadMap) -> None:
        self.map = road_map
        self.ids = [lid for lid in sorted(road_map.lanes)
                    if road_map.lanes[lid].lane_type in (LaneType.VEHICLE, LaneType.BUS)]
        self.tree = STRtree([road_map.lanes[i].polygon for i in self.ids]) if self.ids else None
        self._reach: dict[int, dict[int, int]] = {}

    def _reachable(self, lid: int, depth: int = 3) -> dict[int, int]:
        """Lanes reachable from ``lid`` along successors -> number of hops (<= depth)."""
        if lid not in self._reach:
            out, frontier = {}, [lid]
            for hop in range(1, depth + 1):
                nxt = []
                for a in frontier:
                    for b in self.map.lanes[a].successors:
                        if b not in out:
                            out[b] = hop
                            nxt.append(b)
                frontier = nxt
            self._reach[lid] = out
        return self._reach[lid]

    def _transition(self, a: int, b: int) -> float:
        if a == b:
            return 0.0
        hops = self._reachable(a).get(b)
        if hops is not None:
            return 0.3 * hops
        la = self.map.lanes[a]
        if b in (la.left, la.right):
            return 2.0
        if any(b in (self.map.lanes[s].left, self.map.lanes[s].right) for s in la.successors) or \
                any(s in (self.map.lanes[b].left, self.map.lanes[b].right) for s in la.successors):
            return 2.5  # a lane change across a lane boundary
        if a in self._reachable(b):
            return 4.0  # backwards: jitter at a lane end
        return 12.0

    def candidates(self, xy: Array, yaw: Array) -> list[dict[int, float]]:
        """Per sample, candidate lane -> emission cost (lateral offset + heading error)."""
        n = len(xy)
        out: list[dict[int, float]] = [{} for _ in range(n)]
        if self.tree is None or n == 0:
            return out
        pts = shapely.points(xy)
        hits: dict[int, list[tuple[int, float]]] = {}
        pi, li = self.tree.query(pts, predicate="intersects")
        for p, k in zip(pi, li):
            hits.setdefault(int(k), []).append((int(p), 0.0))
        inside = np.zeros(n, bool)
        inside[pi] = True
        if (~inside).any():
            idx = np.flatnonzero(~inside)
            pj, lj = self.tree.query(pts[idx], predicate="dwithin", distance=self.NEAR)
            for p, k in zip(pj, lj):
                hits.setdefault(int(k), []).append((int(idx[p]), 2.0))
        for k, pairs in hits.items():
            lane = self.map.lanes[self.ids[k]]
            pidx = np.array([p for p, _ in pairs])
            extra = np.array([e for _, e in pairs])
            s, lat = project_points(lane.centerline, lane.s, xy[pidx])
            h = np.interp(s, lane.s, np.unwrap(lane.headings))
            dh = np.abs(wrap_angle(h - yaw[pidx]))
            for p, c_lat, c_dh, e in zip(pidx, np.abs(lat), dh, extra):
                if c_dh <= self.MAX_HEADING:
                    out[p][self.ids[k]] = float(c_lat + 4.0 * c_dh + e)
        return out

    def match(self, xy: Array, yaw: Array) -> list[int | None]:
        """The lane of each sample (None where no lane fits), consistent with the lane graph."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        yaw = np.asarray(yaw, dtype=np.float64).reshape(-1)
        cands = self.candidates(xy, yaw)
        result: list[int | None] = [None] * len(xy)
        k = 0
        while k < len(cands):
            if not cands[k]:
                k += 1
                continue
            end = k
            while end < len(cands) and cands[end]:
                end += 1
            for i, lid in zip(range(k, end), self._viterbi(cands[k:end])):
                result[i] = lid
            k = end
        return result

    def _viterbi(self, cands: list[dict[int, float]]) -> list[int]:
        cost = dict(cands[0])
        back: list[dict[int, int]] = []
        for step in cands[1:]:
            new, ptr = {}, {}
            for b, emit in step.items():
                best_a, best_c = None, math.inf
                for a, ca in cost.items():
                    c = ca + self._transition(a, b)
                    if c < best_c or (c == best_c and best_a is not None and a < best_a):
                        best_a, best_c = a, c
                new[b], ptr[b] = best_c + emit, best_a
            cost = new
            back.append(ptr)
        last = min(cost, key=lambda lid: (cost[lid], lid))
        path = [last]
        for ptr in reversed(back):
            path.append(ptr[path[-1]])
        return path[::-1]


def _dedupe(seq) -> list[int]:
    out: list[int] = []
    for x in seq:
        if x is not None and (not out or out[-1] != x):
            out.append(int(x))
    return out


def route_roadblocks(road_map: RoadMap, lanes: list[int]) -> tuple[int, ...]:
    """Roadblock sequence of a lane sequence, gaps bridged by shortest roadblock-graph paths."""
    rbs = _dedupe(road_map.lanes[lid].roadblock for lid in lanes)
    if not rbs:
        return ()
    g = road_map.roadblock_graph
    out = [rbs[0]]
    for rb in rbs[1:]:
        if not g.has_edge(out[-1], rb):
            try:
                bridge = nx.shortest_path(g, out[-1], rb)
            except nx.NetworkXNoPath:
                bridge = [out[-1], rb]
            if len(bridge) <= 5:
                out.extend(bridge[1:-1])
        out.append(rb)
    return tuple(_dedupe(out))


# ---------------------------------------------------------------------------- the adapter
def _annotation_file(log_dir: Path) -> Path:
    for name in (ANNOTATIONS, ANNOTATIONS_WITH_EGO):
        if (log_dir / name).exists():
            return log_dir / name
    raise SahError(f"{log_dir / ANNOTATIONS}: missing file (nor {ANNOTATIONS_WITH_EGO})")


def _read_ego(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(timestamps [N] int64, translations [N, 3], rotations [N, 3, 3]) sorted, duplicates dropped."""
    df = _read_feather(path, POSE_COLUMNS)
    if len(df) < 2:
        raise SahError(f"{path}: only {len(df)} ego pose(s)")
    ts = df["timestamp_ns"].to_numpy(dtype=np.int64)
    order = np.argsort(ts, kind="stable")
    ts = ts[order]
    keep = np.concatenate([[True], np.diff(ts) > 0])
    sel = order[keep]
    t = df[["tx_m", "ty_m", "tz_m"]].to_numpy(dtype=np.float64)[sel]
    r = _rotations(df[["qw", "qx", "qy", "qz"]].to_numpy(dtype=np.float64)[sel], path)
    return ts[keep], t, r


def _ego_at(ts_query: np.ndarray, ts: np.ndarray, t: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego translation/rotation at ``ts_query`` (the exact pose when within POSE_TOL_S, else linear)."""
    i = np.clip(np.searchsorted(ts, ts_query), 1, len(ts) - 1)
    t0, t1 = ts[i - 1], ts[i]
    f = np.clip((ts_query - t0) / np.maximum(t1 - t0, 1).astype(np.float64), 0.0, 1.0)
    near = np.where(np.abs(ts_query - t0) <= np.abs(t1 - ts_query), i - 1, i)
    exact = np.abs(ts[near] - ts_query) <= POSE_TOL_S * 1e9
    trans = t[i - 1] + f[:, None] * (t[i] - t[i - 1])
    rot = r[i - 1] + f[:, None, None] * (r[i] - r[i - 1])
    u, _, vt = np.linalg.svd(rot)  # back onto SO(3)
    rot = u @ vt
    trans[exact] = t[near[exact]]
    rot[exact] = r[near[exact]]
    return trans, rot


def _yaw(r: np.ndarray) -> np.ndarray:
    return np.arctan2(r[..., 1, 0], r[..., 0, 0])


def _ego_states(rel: np.ndarray, t: np.ndarray, r: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``[T, S]`` rear-axle ego states at the grid times from the raw poses."""
    yaw = np.unwrap(_yaw(r))
    fit = local_poly_fit(rel, np.column_stack([t[:, 0], t[:, 1], yaw]), grid, EGO_SMOOTH_S, 2)
    x, y, h = fit[:, 0, 0], fit[:, 0, 1], fit[:, 0, 2]
    vxg, vyg, yaw_rate = fit[:, 1, 0], fit[:, 1, 1], fit[:, 1, 2]
    axg, ayg, yaw_acc = fit[:, 2, 0], fit[:, 2, 1], fit[:, 2, 2]
    c, s = np.cos(h), np.sin(h)
    ego = np.zeros((len(grid), len(StateIdx)))
    ego[:, StateIdx.X], ego[:, StateIdx.Y], ego[:, StateIdx.YAW] = x, y, wrap_angle(h)
    ego[:, StateIdx.VX] = c * vxg + s * vyg
    ego[:, StateIdx.VY] = -s * vxg + c * vyg
    ego[:, StateIdx.AX] = c * axg + s * ayg
    ego[:, StateIdx.AY] = -s * axg + c * ayg
    ego[:, StateIdx.YAW_RATE] = yaw_rate
    ego[:, StateIdx.YAW_ACC] = yaw_acc
    v = ego[:, StateIdx.VX]
    curvature = yaw_rate * v / (v**2 + 1.0)  # regularised yaw_rate / v (no blow-up when stopped)
    steer = np.clip(np.arctan(PACIFICA.wheel_base * curvature), -STEER_LIMIT, STEER_LIMIT)
    ego[:, StateIdx.STEER] = steer
    ego[:, StateIdx.STEER_RATE] = np.gradient(steer, DT) if len(steer) > 1 else 0.0
    return ego


def _track_grid(tau: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Validity ``[T]`` of a track seen at sorted times ``tau`` on the grid."""
    i = np.searchsorted(tau, grid)
    lo = np.clip(i - 1, 0, len(tau) - 1)
    hi = np.clip(i, 0, len(tau) - 1)
    near = np.minimum(np.abs(grid - tau[lo]), np.abs(tau[hi] - grid))
    bracket = (i > 0) & (i < len(tau)) & ((tau[hi] - tau[lo]) <= MAX_GAP_S)
    return bracket | (near <= END_TOL_S)


def load_av2_log(log_dir: Path, *, default_speed_limit: SpeedLimitSpec = None, split: str = "av2") -> Scenario:
    """Read one Argoverse 2 sensor-log folder into a :class:`Scenario` (id ``<split>/<log_id>``).

    Args:
        log_dir: the log folder (``city_SE3_egovehicle.feather``, annotations, ``map/``).
        default_speed_limit: speed limit [m/s] of every lane (the maps have none): a number, a
            mapping city code -> value, or None for ``sah_cli.map.av2.AV2_CITY_SPEED_LIMITS``.
        split: the first part of the scenario id.
    Raises:
        SahError: one line naming the file, for a missing or damaged file or a log too short.
    """
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise SahError(f"{log_dir}: not a log folder")
    log_id = log_dir.name
    ego_path = log_dir / EGO_POSES
    ann_path = _annotation_file(log_dir)
    ts, trans, rots = _read_ego(ego_path)
    ann = _read_feather(ann_path, ANNOTATION_COLUMNS)
    map_path = find_map_file(log_dir)
    road_map = load_av2_map(map_path, default_speed_limit=default_speed_limit)
    code = city_code(map_path)

    ann = ann[ann["category"].astype(str) != EGO_CATEGORY]
    ann_ts = ann["timestamp_ns"].to_numpy(dtype=np.int64)
    # only sweeps the ego poses cover can be placed in the city frame
    inside = (ann_ts >= ts[0] - END_TOL_S * 1e9) & (ann_ts <= ts[-1] + END_TOL_S * 1e9)
    ann, ann_ts = ann[inside], ann_ts[inside]

    t0 = int(ts[0])
    t_end = int(ts[-1])
    if len(ann_ts):
        t0 = max(t0, int(ann_ts.min()))
        t_end = min(t_end, int(ann_ts.max()))
    span = (t_end - t0) / 1e9
    steps = int(math.floor((span + COVER_TOL_S) / DT + 1e-9))
    if steps - HISTORY_STEPS < 1:
        raise SahError(f"{ego_path}: the log covers {span:.2f} s, need more than {HISTORY_STEPS * DT:.1f} s "
                       f"of history plus one step")
    num_steps = steps + 1
    duration = round((steps - HISTORY_STEPS) * DT, 1)
    grid = np.arange(num_steps) * DT
    rel = (ts - t0) / 1e9
    window = (rel >= -4 * EGO_SMOOTH_S) & (rel <= grid[-1] + 4 * EGO_SMOOTH_S)
    covered = rel[(rel >= -MAX_POSE_GAP_S) & (rel <= grid[-1] + MAX_POSE_GAP_S)]
    gaps = np.diff(np.concatenate([[min(0.0, covered[0]) if len(covered) else 0.0], covered,
                                   [max(grid[-1], covered[-1]) if len(covered) else grid[-1]]]))
    if len(covered) < 2 or gaps.max() > MAX_POSE_GAP_S:
        where = float(covered[np.argmax(np.diff(covered))]) if len(covered) > 1 else 0.0
        raise SahError(f"{ego_path}: the ego poses have a gap of {gaps.max():.2f} s (near t={where:.1f} s of the log)")
    ego = _ego_states(rel[window], trans[window], rots[window], grid)

    agents, uuids = _agents(ann, ann_ts, ts, trans, rots, t0, grid, ann_path)
    matcher = LaneMatcher(road_map)
    agents = _with_lanes(agents, matcher)

    # route, goal and goal lanes from the lanes of the logged ego path
    ego_lanes_all = matcher.match(ego[:, :2], ego[:, StateIdx.YAW])
    ego_lanes = ego_lanes_all[HISTORY_STEPS:]
    lane_seq = _dedupe(ego_lanes)
    route = route_roadblocks(road_map, lane_seq)
    final_lane = next((lid for lid in reversed(ego_lanes) if lid is not None), None)
    if final_lane is None:
        final_lane = road_map.lane_at(ego[-1, :2], float(ego[-1, StateIdx.YAW]), max_dist=10.0)
    goal_lanes = (tuple(road_map.roadblocks[road_map.lanes[final_lane].roadblock].lanes)
                  if final_lane is not None else ())
    on_lane = float(np.mean([lid is not None for lid in ego_lanes_all]))

    meta = {
        "source": "argoverse2", "log_id": log_id, "city": code, "annotations_file": ann_path.name,
        "t0_ns": t0, "speed_limit_mps": map_speed_limit(road_map),
        "speed_limit_source": "default for the city (Argoverse 2 maps have no speed limits)",
        "ego_lanes": lane_seq, "ego_on_lane_fraction": round(on_lane, 4), "track_uuids": uuids,
        "license": LICENSE,
    }
    return Scenario(
        id=f"{split}/{log_id}", type="av2", town=city_name(code), seed=_seed(log_id), duration_s=duration,
        map=road_map, ego=ego, agents=agents, light_groups=np.zeros(0, np.int64),
        light_states=np.zeros((num_steps, 0), np.uint8), route=route, goal=ego[-1, :3].copy(),
        goal_lanes=goal_lanes, expert_reference=ego[HISTORY_STEPS:, :3].copy(),
        obstacle_points=np.zeros((0, 2)), meta=meta,
    )


def _seed(log_id: str) -> int:
    hexits = "".join(ch for ch in log_id if ch in "0123456789abcdefABCDEF")[:8]
    return int(hexits, 16) if hexits else 0


def _agents(ann: pd.DataFrame, ann_ts: np.ndarray, ts, trans, rots, t0: int, grid: np.ndarray,
            path: Path) -> tuple[AgentTracks, list[str]]:
    num_steps = len(grid)
    if len(ann) == 0:
        return AgentTracks.empty(num_steps), []
    e_t, e_r = _ego_at(ann_ts, ts, trans, rots)
    p_ego = ann[["tx_m", "ty_m", "tz_m"]].to_numpy(dtype=np.float64)
    r_box = _rotations(ann[["qw", "qx", "qy", "qz"]].to_numpy(dtype=np.float64), path)
    p_city = np.einsum("nij,nj->ni", e_r, p_ego) + e_t
    yaw_city = _yaw(np.einsum("nij,njk->nik", e_r, r_box))
    rel = (ann_ts - t0) / 1e9
    frame = pd.DataFrame({
        "uuid": ann["track_uuid"].astype(str).to_numpy(), "category": ann["category"].astype(str).to_numpy(),
        "t": rel, "x": p_city[:, 0], "y": p_city[:, 1], "yaw": yaw_city,
        "l": ann["length_m"].to_numpy(dtype=np.float64), "w": ann["width_m"].to_numpy(dtype=np.float64),
        "h": ann["height_m"].to_numpy(dtype=np.float64),
    }).sort_values(["uuid", "t"], kind="stable")

    tracks = []
    for uuid, tr in frame.groupby("uuid", sort=True):
        tr = tr.drop_duplicates("t", keep="first")
        tau = tr["t"].to_numpy()
        valid = _track_grid(tau, grid)
        if not valid.any():
            continue
        tracks.append((float(tau[0]), str(uuid), tr, valid))
    tracks.sort(key=lambda x: (x[0], x[1]))

    n = len(tracks)
    states = np.zeros((n, num_steps, 5))
    valid = np.zeros((n, num_steps), bool)
    types = np.zeros(n, np.int64)
    size = np.zeros((n, 3))
    behavior = np.zeros(n, np.int64)
    for k, (_, _, tr, ok) in enumerate(tracks):
        cat = tr["category"].mode().iloc[0]
        at = CATEGORY_TYPES.get(cat, AgentType.GENERIC_OBJECT)
        types[k] = at
        size[k] = (tr["l"].median(), tr["w"].median(), tr["h"].median())
        tau = tr["t"].to_numpy()
        xy = tr[["x", "y"]].to_numpy()
        yaw = np.unwrap(tr["yaw"].to_numpy())
        valid[k] = ok
        g = grid[ok]
        if at in STATIC_TYPES:
            behavior[k] = Behavior.STOPPED
            mean_yaw = math.atan2(float(np.sin(yaw).mean()), float(np.cos(yaw).mean()))
            states[k, ok] = (float(np.median(xy[:, 0])), float(np.median(xy[:, 1])), mean_yaw, 0.0, 0.0)
            continue
        states[k, ok, 0] = np.interp(g, tau, xy[:, 0])
        states[k, ok, 1] = np.interp(g, tau, xy[:, 1])
        states[k, ok, 2] = wrap_angle(np.interp(g, tau, yaw))
        vel = local_poly_fit(tau, xy, g, AGENT_SMOOTH_S, 1)[:, 1, :]
        states[k, ok, 3], states[k, ok, 4] = vel[:, 0], vel[:, 1]
        if at == AgentType.VEHICLE:
            moved = float(np.linalg.norm(xy - xy[0], axis=1).max())
            if moved < PARKED_MAX_MOVE and float(np.hypot(vel[:, 0], vel[:, 1]).max()) < PARKED_MAX_SPEED:
                behavior[k] = Behavior.STOPPED  # parked (or held for the whole log)
    agents = AgentTracks(
        ids=np.arange(1, n + 1), types=types, size=size, states=states, valid=valid, behavior=behavior,
        lanes=tuple(() for _ in range(n)), trigger_distance=np.full(n, np.nan), ped_path=np.full((n, 4), np.nan),
        cross_time=np.full(n, np.nan),
    )
    return agents, [t[1] for t in tracks]


def _with_lanes(agents: AgentTracks, matcher: LaneMatcher) -> AgentTracks:
    """Vehicles get the lane sequence they follow in the log."""
    lanes = list(agents.lanes)
    for k in np.flatnonzero(agents.types == AgentType.VEHICLE):
        ok = agents.valid[k]
        st = agents.states[k, ok]
        lanes[k] = tuple(_dedupe(matcher.match(st[:, :2], st[:, 2])))
    return AgentTracks(ids=agents.ids, types=agents.types, size=agents.size, states=agents.states,
                       valid=agents.valid, behavior=agents.behavior, lanes=tuple(lanes),
                       trigger_distance=agents.trigger_distance, ped_path=agents.ped_path,
                       cross_time=agents.cross_time)


def load_av2_split(root: Path, *, default_speed_limit: SpeedLimitSpec = None, split: str = "av2",
                   ) -> tuple[list[Scenario], list[tuple[str, str]]]:
    """Load every log folder under ``root`` (its sub-folders, or ``root`` itself when it is one).

    Returns:
        (scenarios in folder-name order, [(folder, one-line error)] for the folders that failed).
    Raises:
        SahError: when ``root`` is not a folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise SahError(f"{root}: the av2 split root is not a folder")
    folders = [root] if (root / EGO_POSES).exists() else sorted(
        p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    scenarios, errors = [], []
    for folder in folders:
        try:
            scenarios.append(load_av2_log(folder, default_speed_limit=default_speed_limit, split=split))
        except SahError as e:
            errors.append((str(folder), str(e).strip().splitlines()[0] if str(e).strip() else "error"))
        except Exception as e:  # one bad folder must not stop the others
            errors.append((str(folder), f"{folder}: {_one_line(e)}"))
    return scenarios, errors


__all__ = [
    "ANNOTATIONS", "ANNOTATIONS_WITH_EGO", "CATEGORY_TYPES", "EGO_POSES", "LaneMatcher", "load_av2_log",
    "load_av2_split", "local_poly_fit", "route_roadblocks",
]
