"""The kernels of the IDM observations (:mod:`sah_cli.sim.observations`): the IDM parameters, the
IDM acceleration, the batched lead search over agent path windows with its oriented-box
prefilter, and the box geometry of the ego and the objects. Pure functions of arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sah_cli.geometry import Array
from sah_cli.sim.types import PACIFICA, VehicleParameters
from sah_cli.types import StateIdx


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
    lookahead: float = 400.0  # cap of the lead search ahead of the front bumper (nuPlan: the whole path) [m]
    path_spacing: float = 1.0  # resampling of the agent paths [m]
    min_path_ahead: float = 20.0  # nuPlan minimum_path_length: keep this + v_target * headway ahead [m]
    expanded_horizon: float = 3.0  # interPlan's ego_expanded constant-velocity horizon [s]


# ---------------------------------------------------------------------------- kernels
def idm_acceleration(v: Array, v_target: Array, gap: Array, v_lead: Array, cfg: IDMConfig) -> Array:
    """IDM acceleration as nuPlan's ``IDMPolicy`` computes it, clipped to ``[-decel_max, accel_max]``.

    ``s* = s0 + v T + v (v - v_lead) / (2 sqrt(a b))`` with no clamp (nuPlan's; s* may go below s0
    behind a faster lead) and the gap floored at ``s0`` (nuPlan's guard against a zero division).

    Args:
        v, v_target, gap, v_lead: ``[N]`` speed [m/s], desired speed [m/s], gap to the lead as
            nuPlan measures it (from the agent's projected footprint, see
            :mod:`sah_cli.sim.observations`; ``inf``: nothing ahead) [m] and the lead's speed
            along the path [m/s].
    Returns:
        ``[N]`` acceleration [m/s^2].
    """
    a, b = cfg.accel_max, cfg.decel_max
    s_star = cfg.min_gap + v * cfg.headway + v * (v - v_lead) / (2.0 * np.sqrt(a * b))
    free = (v / np.maximum(v_target, 0.1)) ** cfg.exponent
    interaction = (s_star / np.maximum(gap, cfg.min_gap)) ** 2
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
                s_end: Array, stride: int = 4) -> tuple[Array, Array, np.ndarray]:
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
        s_end: ``[N]`` arc length where each agent's path (its search range) ends: an object that
            starts beyond it is not on the path.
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
    hit = (s.max(1) > sf) & (lat.max(1) >= -hw) & (lat.min(1) <= hw) & (s_min < s_end[ii])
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


def oriented_boxes(x: Array, y: Array, c: Array, s: Array, half_length: Array, half_width: Array) -> Array:
    """``[N, 4, 2]`` box corners from centres, heading cosines/sines and half sizes ``[N]``."""
    lon, lat = half_length[:, None] * _LON, half_width[:, None] * _LAT
    out = np.empty((len(x), 4, 2))
    out[..., 0] = x[:, None] + c[:, None] * lon - s[:, None] * lat
    out[..., 1] = y[:, None] + s[:, None] * lon + c[:, None] * lat
    return out


def overlap_one_many(a: Array, b: Array) -> np.ndarray:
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
class EgoGeometry:
    """The ego's geometry at one step: box centre, heading, corners, speed and global velocity."""

    cx: float
    cy: float
    c: float
    s: float
    corners: Array  # [4, 2]
    speed: float  # longitudinal [m/s]
    velocity: Array  # [2] global [m/s]

    @staticmethod
    def of(state: Array, params: VehicleParameters = PACIFICA) -> EgoGeometry:
        yaw = float(state[StateIdx.YAW])
        c, s = np.cos(yaw), np.sin(yaw)
        d = params.rear_axle_to_center
        cx, cy = float(state[StateIdx.X]) + d * c, float(state[StateIdx.Y]) + d * s
        vx, vy = float(state[StateIdx.VX]), float(state[StateIdx.VY])
        corners = oriented_boxes(np.array([cx]), np.array([cy]), np.array([c]), np.array([s]),
                         np.array([params.length / 2.0]), np.array([params.width / 2.0]))[0]
        return EgoGeometry(cx, cy, c, s, corners, vx, np.array([c * vx - s * vy, s * vx + c * vy]))

    def stretched(self, extra: float, cap: float = 0.0, params: VehicleParameters = PACIFICA) -> Array:
        """``[4, 2]`` corners of the box stretched forward by ``extra`` metres, plus ``cap`` metres
        beyond both ends (a square buffer cap); ``cap = 0`` keeps the rear bumper fixed."""
        h = extra / 2.0
        return oriented_boxes(np.array([self.cx + h * self.c]), np.array([self.cy + h * self.s]), np.array([self.c]),
                              np.array([self.s]), np.array([params.length / 2.0 + h + cap]),
                              np.array([params.width / 2.0]))[0]


def ego_box(ego_state: Array, params: VehicleParameters = PACIFICA) -> Array:
    """``[4, 2]`` corners of the ego box from a rear-axle state ``[S]``."""
    return EgoGeometry.of(np.asarray(ego_state, dtype=np.float64), params).corners


def box_outline(corners: Array) -> Array:
    """``[..., 4, 2]`` corners -> ``[..., 6, 2]`` outline points (the two front corners repeated)."""
    return np.concatenate([corners, corners[..., :2, :]], axis=-2)
