"""PDM path: a polyline with arc length, pose interpolation, projection and parallel offsets.

Re-implements the behaviour of PDM's ``PDMPath`` (pdm_nuplan_facts.md A.4): vertex headings point
to the next vertex (the last copies the previous), headings are unwrapped and interpolated
linearly in arc length, queries are clipped to ``[1e-5, length]``. Projection is a vectorised
nearest-segment search, coarse (every ``stride``-th vertex) then fine (the segments around the
nearest coarse vertex), optionally restricted to an arc-length window.
"""

from __future__ import annotations

import numpy as np

from sah_cli.geometry import Array, wrap_angle

_S_MIN = 1e-5  # [m] PDM clips interpolation queries to [1e-5, length]


class Path:
    """A polyline ``[P, 2]`` with per-vertex headings and cumulative arc length.

    Consecutive duplicate vertices (lane joints) are dropped unless ``dedupe`` is False. ``heading``
    may be given (offset paths keep the headings of the path they were shifted from, and their
    vertices, so that vertex ``i`` of an offset path corresponds to vertex ``i`` of its source).
    """

    def __init__(self, xy: Array, heading: Array | None = None, dedupe: bool = True) -> None:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        keep = np.ones(len(xy), dtype=bool)
        if dedupe:
            keep[1:] = np.any(np.abs(np.diff(xy, axis=0)) > 1e-9, axis=1)
        xy = xy[keep]
        if len(xy) < 2:
            raise ValueError(f"Path: need at least 2 distinct vertices, got {len(xy)}")
        if heading is None:
            d = np.diff(xy, axis=0)
            h = np.arctan2(d[:, 1], d[:, 0])
            heading = np.concatenate([h, h[-1:]])
        else:
            heading = np.asarray(heading, dtype=np.float64).reshape(-1)[keep]
        self.xy = np.ascontiguousarray(xy)
        self.heading = np.unwrap(heading)
        d = np.diff(xy, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        self.seg_len = seg
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self._dx, self._dy = np.ascontiguousarray(d[:, 0]), np.ascontiguousarray(d[:, 1])
        self._inv_len2 = 1.0 / np.maximum(seg * seg, 1e-18)
        for arr in (self.xy, self.heading, self.seg_len, self.s, self._dx, self._dy, self._inv_len2):
            arr.flags.writeable = False

    @property
    def typical_spacing(self) -> float:
        """Median vertex spacing [m]."""
        return float(np.median(self.seg_len)) if len(self.seg_len) else 1.0

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def __len__(self) -> int:
        return len(self.xy)

    # ------------------------------------------------------------------------------ interpolation
    def interpolate(self, s: Array) -> Array:
        """Poses ``[..., 3]`` (x, y, heading wrapped to [-pi, pi)) at arc lengths ``s [...]`` [m]."""
        s = np.minimum(np.maximum(np.asarray(s, dtype=np.float64), _S_MIN), self.length)
        out = np.empty((*s.shape, 3))
        out[..., 0] = np.interp(s, self.s, self.xy[:, 0])
        out[..., 1] = np.interp(s, self.s, self.xy[:, 1])
        out[..., 2] = wrap_angle(np.interp(s, self.s, self.heading))
        return out

    def heading_at(self, s: Array) -> Array:
        """Unwrapped heading ``[...]`` at arc lengths ``s``."""
        return np.interp(np.minimum(np.maximum(s, _S_MIN), self.length), self.s, self.heading)

    def segment_at(self, s: Array) -> np.ndarray:
        """Index of the segment holding arc length ``s`` (clipped to the path)."""
        return np.minimum(np.maximum(np.searchsorted(self.s, s, side="right") - 1, 0), len(self.seg_len) - 1)

    def s_at(self, seg: np.ndarray, frac: Array) -> Array:
        """Arc length at fraction ``frac`` of segment ``seg`` (both ``[...]``)."""
        return self.s[seg] + frac * self.seg_len[seg]

    def offset(self, distance: float) -> Path:
        """The parallel path shifted by ``distance`` to the left of travel (PDM: vertex-wise, same headings)."""
        h = self.heading
        xy = self.xy + distance * np.stack([-np.sin(h), np.cos(h)], axis=1)
        return Path(xy, heading=h, dedupe=False)

    # ------------------------------------------------------------------------------ projection
    def frenet(self, points: Array, s_lo: float = -np.inf, s_hi: float = np.inf, stride: int = 8,
               hint: np.ndarray | None = None, span: int = 0) -> tuple[Array, Array, np.ndarray, Array]:
        """Nearest point on the path for every point.

        Args:
            points: ``[..., 2]``.
            s_lo, s_hi: only vertices with arc length in this window (plus one on each side) are
                searched.
            stride: vertices per coarse step.
            hint, span: optional ``[...]`` segment index near each point; then only the segments
                ``hint - span .. hint + span`` are searched (no coarse step).
        Returns:
            ``s`` arc length [m], ``l`` signed lateral offset [m] (positive = left), the segment
            index and the fraction along it (all ``[...]``).
        """
        points = np.asarray(points, dtype=np.float64)
        shape = points.shape[:-1]
        pts = points.reshape(-1, 2)
        last = len(self.xy) - 1
        i0 = max(int(np.searchsorted(self.s, s_lo, side="left")) - 1, 0)
        i1 = min(int(np.searchsorted(self.s, s_hi, side="right")), last)
        if i1 <= i0:
            i0, i1 = max(min(i0, last - 1), 0), max(min(i0, last - 1), 0) + 1
        if hint is None:
            coarse = np.arange(i0, i1 + 1, stride)
            if coarse[-1] != i1:
                coarse = np.append(coarse, i1)
            cxy = self.xy[coarse]
            # Shape: (Q, Pc) squared distances to the coarse vertices.
            d2c = (pts[:, None, 0] - cxy[None, :, 0]) ** 2 + (pts[:, None, 1] - cxy[None, :, 1]) ** 2
            centre = coarse[np.argmin(d2c, axis=1)]
            around = np.arange(-stride, stride)
        else:
            centre = np.asarray(hint, dtype=np.int64).reshape(-1)
            around = np.arange(-span, span + 1)
        # Shape: (Q, W) candidate segments around the nearest coarse vertex (or the hint).
        seg = np.minimum(np.maximum(centre[:, None] + around[None, :], i0), i1 - 1)
        dx, dy = self._dx[seg], self._dy[seg]
        px, py = pts[:, 0:1] - self.xy[seg, 0], pts[:, 1:2] - self.xy[seg, 1]
        t = np.minimum(np.maximum((px * dx + py * dy) * self._inv_len2[seg], 0.0), 1.0)
        ex, ey = px - t * dx, py - t * dy
        k = np.argmin(ex * ex + ey * ey, axis=1)
        rows = np.arange(len(pts))
        best_seg, best_t = seg[rows, k], t[rows, k]
        cross = dx[rows, k] * py[rows, k] - dy[rows, k] * px[rows, k]
        dist = np.hypot(ex[rows, k], ey[rows, k])
        lat = np.where(cross < 0, -dist, dist)
        s = self.s_at(best_seg, best_t)
        return s.reshape(shape), lat.reshape(shape), best_seg.reshape(shape), best_t.reshape(shape)

    def coarse_vertices(self, s_lo: float = -np.inf, s_hi: float = np.inf, stride: int = 8) -> tuple[Array, float]:
        """Every ``stride``-th vertex within the arc-length window (ends included), and the largest
        arc length between consecutive ones: every path point of the window lies within half of
        it (along the path, hence also in straight line) of a returned vertex."""
        last = len(self.xy) - 1
        i0 = min(max(int(np.searchsorted(self.s, s_lo, side="left")) - 1, 0), last - 1)
        i1 = max(min(int(np.searchsorted(self.s, s_hi, side="right")), last), i0 + 1)
        idx = np.arange(i0, i1 + 1, stride)
        if idx[-1] != i1:
            idx = np.append(idx, i1)
        return self.xy[idx], float(np.max(np.diff(self.s[idx])))

    def project(self, points: Array, s_lo: float = -np.inf, s_hi: float = np.inf) -> Array:
        """Arc length ``[...]`` of the nearest path point to each of ``points [..., 2]``."""
        return self.frenet(points, s_lo, s_hi)[0]
