"""Pure numpy geometry: angles, SE(2) transforms, polylines and oriented boxes, all vectorised."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


def frozen_scalars(*values: float) -> tuple[np.ndarray, ...]:
    """Read-only 0-d float64 arrays of ``values``, for constants of small-array hot loops.

    numpy 2 promotes a Python float operand of a ufunc slowly: on a 15-wide row ``np.maximum(a,
    1.1)`` takes ~3x as long as with a 0-d array of the same value (``a * 1.1`` ~1.6x). The
    arithmetic is the same float64 operation either way, so results are bit for bit equal.
    """
    out = tuple(np.array(v, dtype=np.float64) for v in values)
    for a in out:
        a.flags.writeable = False
    return out


def wrap_angle(a: npt.ArrayLike) -> Array:
    """Wrap angles to [-pi, pi)."""
    a = np.asarray(a, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def rotation(yaw: npt.ArrayLike) -> Array:
    """Rotation matrices ``[..., 2, 2]`` for angles ``[...]``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_local(points: Array, origin: Array) -> Array:
    """Express poses or points ``[..., 2|3]`` in the frame of ``origin`` (x, y, yaw)."""
    points = np.asarray(points, dtype=np.float64)
    d = points[..., :2] - origin[:2]
    c, s = np.cos(origin[2]), np.sin(origin[2])
    out = np.empty_like(points)
    out[..., 0] = c * d[..., 0] + s * d[..., 1]
    out[..., 1] = -s * d[..., 0] + c * d[..., 1]
    if points.shape[-1] > 2:
        out[..., 2] = wrap_angle(points[..., 2] - origin[2])
        out[..., 3:] = points[..., 3:]
    return out


def to_global(points: Array, origin: Array) -> Array:
    """Inverse of :func:`to_local`."""
    points = np.asarray(points, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    out = np.empty_like(points)
    out[..., 0] = c * points[..., 0] - s * points[..., 1] + origin[0]
    out[..., 1] = s * points[..., 0] + c * points[..., 1] + origin[1]
    if points.shape[-1] > 2:
        out[..., 2] = wrap_angle(points[..., 2] + origin[2])
        out[..., 3:] = points[..., 3:]
    return out


def box_corners(x: Array, y: Array, yaw: Array, length: Array, width: Array) -> Array:
    """Corners of oriented boxes centred at (x, y).

    Args:
        x, y, yaw, length, width: broadcastable arrays ``[...]``.
    Returns:
        ``[..., 4, 2]`` corners in the order front-left, front-right, rear-right, rear-left.
    """
    x, y, yaw, length, width = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64) for v in
                                                     (x, y, yaw, length, width)))
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2.0, width / 2.0
    # Shape: (..., 4) local corner offsets along and across the heading.
    lon = np.stack([hl, hl, -hl, -hl], -1)
    lat = np.stack([hw, -hw, -hw, hw], -1)
    cx = x[..., None] + c[..., None] * lon - s[..., None] * lat
    cy = y[..., None] + s[..., None] * lon + c[..., None] * lat
    return np.stack([cx, cy], -1)


def boxes_overlap(a: Array, b: Array) -> npt.NDArray[np.bool_]:
    """Separating-axis test between convex quadrilaterals.

    Args:
        a, b: corners ``[..., 4, 2]`` (broadcastable leading dims).
    Returns:
        ``[...]`` True where the boxes overlap (touching counts as overlap).
    """
    a, b = np.broadcast_arrays(a, b)
    overlap = np.ones(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        for k in range(2):  # rectangles: two edge normals each
            edge = poly[..., k + 1, :] - poly[..., k, :]
            normal = np.stack([-edge[..., 1], edge[..., 0]], -1)
            pa = np.einsum("...ij,...j->...i", a, normal)
            pb = np.einsum("...ij,...j->...i", b, normal)
            sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
            overlap &= ~sep
    return overlap


def polyline_headings(xy: Array) -> Array:
    """Heading of each vertex of a polyline ``[P, 2]`` (direction to the next vertex; last repeats)."""
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]]) if len(h) else np.zeros(len(xy))


def arc_length(xy: Array) -> Array:
    """Cumulative arc length ``[P]`` of a polyline ``[P, 2]`` (starts at 0)."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample_polyline(xy: Array, spacing: float) -> Array:
    """Resample a polyline ``[P, 2]`` at (nearly) uniform ``spacing`` metres, keeping both ends."""
    s = arc_length(xy)
    n = max(int(np.ceil(s[-1] / spacing)), 1)
    q = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], -1)


def interpolate_polyline(xy: Array, s_cum: Array, s: npt.ArrayLike) -> Array:
    """Points ``[..., 2]`` at arc lengths ``s`` (clipped to the polyline) along ``xy`` ``[P, 2]``."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, s_cum[-1])
    return np.stack([np.interp(s, s_cum, xy[:, 0]), np.interp(s, s_cum, xy[:, 1])], -1)


def interpolate_heading(headings: Array, s_cum: Array, s: npt.ArrayLike) -> Array:
    """Headings at arc lengths ``s`` (linear interpolation of the unwrapped vertex headings)."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, s_cum[-1])
    return wrap_angle(np.interp(s, s_cum, np.unwrap(headings)))


def project_points(xy: Array, s_cum: Array, points: Array) -> tuple[Array, Array]:
    """Project points onto a polyline.

    Args:
        xy: polyline vertices ``[P, 2]`` (P >= 2).
        s_cum: cumulative arc length ``[P]``.
        points: ``[N, 2]``.
    Returns:
        (s, lateral): arc length of the closest point ``[N]`` and signed lateral offset ``[N]``
        (positive = left of the direction of travel).
    """
    points = np.atleast_2d(np.asarray(points, dtype=np.float64))
    ax, ay = xy[:-1, 0], xy[:-1, 1]  # Shape: (P-1,)
    dx, dy = xy[1:, 0] - ax, xy[1:, 1] - ay
    seg_len2 = np.maximum(dx * dx + dy * dy, 1e-12)
    # Shape: (N, P-1) offsets from each segment start and fraction along each segment.
    px = points[:, 0:1] - ax
    py = points[:, 1:2] - ay
    t = np.clip((px * dx + py * dy) / seg_len2, 0.0, 1.0)
    ex = px - t * dx
    ey = py - t * dy
    dist2 = ex * ex + ey * ey
    k = np.argmin(dist2, axis=1)
    idx = np.arange(len(points))
    s = s_cum[k] + t[idx, k] * np.sqrt(seg_len2[k])
    cross = dx[k] * py[idx, k] - dy[k] * px[idx, k]
    lateral = np.sign(cross) * np.sqrt(dist2[idx, k])
    return s, lateral


def offset_polyline(xy: Array, offset: npt.ArrayLike) -> Array:
    """Shift each vertex of ``xy`` ``[P, 2]`` by ``offset`` (scalar or ``[P]``) to the left of travel."""
    h = polyline_headings(xy)
    # average adjacent segment headings so that offsets stay smooth around bends
    if len(xy) > 2:
        hu = np.unwrap(h)
        hm = hu.copy()
        hm[1:-1] = 0.5 * (hu[:-2] + hu[1:-1])
        h = hm
    n = np.stack([-np.sin(h), np.cos(h)], -1)
    return xy + np.asarray(offset, dtype=np.float64)[..., None] * n


def curvature(xy: Array) -> Array:
    """Signed curvature ``[P]`` of a polyline from consecutive heading changes per arc length."""
    h = np.unwrap(polyline_headings(xy))
    s = arc_length(xy)
    if len(xy) < 3:
        return np.zeros(len(xy))
    k = np.gradient(h, s, edge_order=1)
    return np.nan_to_num(k)


def smoothstep5(u: npt.ArrayLike) -> Array:
    """Quintic smooth step on [0, 1] (zero first and second derivative at both ends)."""
    u = np.clip(np.asarray(u, dtype=np.float64), 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u**2)
