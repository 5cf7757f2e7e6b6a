"""Oriented-box kernels for the PDM stages: overlap (separating axes), distance, and the batched
ego-vs-forecast hit search used by the collision and TTC metrics.

Boxes are given by centre, heading (as cos/sin) and half extents, so a whole batch is a handful of
broadcast array operations; touching boxes count as overlapping (as shapely's ``intersects``).
"""

from __future__ import annotations

import numpy as np

from sah_cli.geometry import Array


def obb_overlap(dx: Array, dy: Array, ca: Array, sa: Array, la: Array, wa: Array,
                cb: Array, sb: Array, lb: Array, wb: Array) -> np.ndarray:
    """Separating-axis test between oriented boxes A and B (broadcastable arrays).

    Args:
        dx, dy: centre of B minus centre of A [m].
        ca, sa / cb, sb: cos and sin of the headings.
        la, wa / lb, wb: half length and half width [m] (0 is allowed: a segment).
    Returns:
        bool, True where the boxes overlap or touch.
    """
    c = np.abs(ca * cb + sa * sb)  # |cos(theta_b - theta_a)|
    s = np.abs(ca * sb - sa * cb)  # |sin(theta_b - theta_a)|
    ok = np.abs(dx * ca + dy * sa) <= la + lb * c + wb * s
    ok &= np.abs(dy * ca - dx * sa) <= wa + lb * s + wb * c
    ok &= np.abs(dx * cb + dy * sb) <= lb + la * c + wa * s
    ok &= np.abs(dy * cb - dx * sb) <= wb + la * s + wa * c
    return ok


def _point_box_distance(px: Array, py: Array, cx: Array, cy: Array, c: Array, s: Array, hl: Array, hw: Array) -> Array:
    dx, dy = px - cx, py - cy
    u = np.abs(dx * c + dy * s) - hl
    v = np.abs(dy * c - dx * s) - hw
    return np.hypot(np.maximum(u, 0.0), np.maximum(v, 0.0))


def obb_distance(ax: Array, ay: Array, ca: Array, sa: Array, la: Array, wa: Array,
                 bx: Array, by: Array, cb: Array, sb: Array, lb: Array, wb: Array) -> Array:
    """Euclidean distance between oriented boxes (0 when they overlap); broadcastable arrays.

    Two disjoint convex polygons are closest at a vertex of one of them, so the distance is the
    smallest corner-to-box distance both ways.
    """
    out = None
    for (px, py, pc, ps, pl, pw), (qx, qy, qc, qs, ql, qw) in (((ax, ay, ca, sa, la, wa), (bx, by, cb, sb, lb, wb)),
                                                               ((bx, by, cb, sb, lb, wb), (ax, ay, ca, sa, la, wa))):
        for fl, fw in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
            cx = px + fl * pl * pc - fw * pw * ps
            cy = py + fl * pl * ps + fw * pw * pc
            d = _point_box_distance(cx, cy, qx, qy, qc, qs, ql, qw)
            out = d if out is None else np.minimum(out, d)
    overlap = obb_overlap(bx - ax, by - ay, ca, sa, la, wa, cb, sb, lb, wb)
    return np.where(overlap, 0.0, out)


DENSE_LIMIT = 2_000_000  # combinations below which the broad phase is one dense distance test


def box_hits(ego_x: Array, ego_y: Array, ego_c: Array, ego_s: Array, ego_hl: float, ego_hw: float,
             obj_x: Array, obj_y: Array, obj_c: Array, obj_s: Array, obj_hl: Array, obj_hw: Array,
             block: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every (proposal, step, offset, object) where the ego box overlaps an object box.

    A broad phase on axis-aligned bounds of blocks of ``block`` steps (all offsets together) when
    there are many combinations, then a centre-distance test against the sum of circumradii
    (dense, in float32 with a 1 mm margin, when there are few), then the exact separating-axis
    test on the survivors.

    Args:
        ego_x, ego_y: ``[N, T, O]`` ego box centres per step and look-ahead offset [m].
        ego_c, ego_s: ``[N, T]`` cos/sin of the ego heading.
        ego_hl, ego_hw: ego half length / half width [m].
        obj_x, obj_y: ``[T, O, M]`` object box centres at the forecast sample each (step,
            offset) is compared against.
        obj_c, obj_s, obj_hl, obj_hw: ``[M]`` object heading cos/sin and half extents.
    Returns:
        Index arrays ``(n, t, o, m)`` of the overlapping pairs (any order).
    """
    n_prop, n_t, n_o = ego_x.shape
    n_obj = obj_x.shape[-1]
    empty = np.zeros(0, dtype=np.int64)
    if n_obj == 0 or n_prop == 0:
        return empty, empty, empty, empty
    r_e = float(np.hypot(ego_hl, ego_hw))
    r_m = np.hypot(obj_hl, obj_hw)
    if n_prop * n_t * n_o * n_obj <= DENSE_LIMIT:
        # few objects: the centre-distance test on every combination at once (float32, relative coordinates)
        ref_x, ref_y = float(ego_x[0, 0, 0]), float(ego_y[0, 0, 0])
        ddx = (obj_x - ref_x).astype(np.float32)[None] - (ego_x - ref_x).astype(np.float32)[..., None]
        ddy = (obj_y - ref_y).astype(np.float32)[None] - (ego_y - ref_y).astype(np.float32)[..., None]
        reach = ((r_e + r_m + 1e-3) ** 2).astype(np.float32)
        n, t, o, m = np.nonzero(ddx * ddx + ddy * ddy <= reach)
        dx = obj_x[t, o, m] - ego_x[n, t, o]
        dy = obj_y[t, o, m] - ego_y[n, t, o]
        hit = obb_overlap(dx, dy, ego_c[n, t], ego_s[n, t], ego_hl, ego_hw, obj_c[m], obj_s[m], obj_hl[m], obj_hw[m])
        return n[hit], t[hit], o[hit], m[hit]
    n_b = -(-n_t // block)
    pad = n_b * block - n_t

    def blocks(a: Array, axis: int) -> Array:
        if pad:
            widths = [(0, 0)] * a.ndim
            widths[axis] = (0, pad)
            a = np.pad(a, widths, mode="edge")
        return a

    # Shape: (N, B, block * O) ego centres per block.
    ex = blocks(ego_x, 1).reshape(n_prop, n_b, block * n_o)
    ey = blocks(ego_y, 1).reshape(n_prop, n_b, block * n_o)
    # Shape: (B, block * O, M) object centres per block.
    ox = blocks(obj_x, 0).reshape(n_b, block * n_o, n_obj)
    oy = blocks(obj_y, 0).reshape(n_b, block * n_o, n_obj)
    near = (ex.min(-1)[:, :, None] - r_e <= ox.max(1)[None] + r_m)
    near &= (ex.max(-1)[:, :, None] + r_e >= ox.min(1)[None] - r_m)
    near &= (ey.min(-1)[:, :, None] - r_e <= oy.max(1)[None] + r_m)
    near &= (ey.max(-1)[:, :, None] + r_e >= oy.min(1)[None] - r_m)
    pn, pb, pm = np.nonzero(near)
    if len(pn) == 0:
        return empty, empty, empty, empty
    # Shape: (K, block, O) candidate (step, offset) of every near (proposal, block, object).
    t = pb[:, None, None] * block + np.arange(block)[None, :, None]
    o = np.broadcast_to(np.arange(n_o)[None, None, :], (len(pn), block, n_o))
    n = np.broadcast_to(pn[:, None, None], o.shape)
    m = np.broadcast_to(pm[:, None, None], o.shape)
    t = np.broadcast_to(t, o.shape)
    valid = t < n_t
    n, t, o, m = n[valid], t[valid], o[valid], m[valid]
    dx = obj_x[t, o, m] - ego_x[n, t, o]
    dy = obj_y[t, o, m] - ego_y[n, t, o]
    close = dx * dx + dy * dy <= (r_e + r_m[m]) ** 2
    n, t, o, m, dx, dy = n[close], t[close], o[close], m[close], dx[close], dy[close]
    hit = obb_overlap(dx, dy, ego_c[n, t], ego_s[n, t], ego_hl, ego_hw, obj_c[m], obj_s[m], obj_hl[m], obj_hw[m])
    return n[hit], t[hit], o[hit], m[hit]


def first_per_group(group: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Indices of the element with the smallest ``order`` in each distinct ``group`` value."""
    if len(group) == 0:
        return np.zeros(0, dtype=np.int64)
    idx = np.lexsort((order, group))
    g = group[idx]
    return idx[np.r_[True, g[1:] != g[:-1]]]
