"""PDM stage 4: proposals, IDM policies unrolled along the centerline and its parallel offsets.

Re-implements PDM's ``PDMProposalManager`` / ``BatchIDMPolicy`` / ``PDMGenerator``
(pdm_nuplan_facts.md A.7): proposal ``i = lateral * n_policies + longitudinal`` follows path
``lateral`` (0: centerline, then the offsets in config order) with the IDM target speed
``fraction[longitudinal] x speed limit``. Its state is (progress along its path, speed); its pose
at each step is the path pose at that progress (rear axle).

Lead agent (every ``lead_update_rate`` steps, copied in between): the objects of the forecast
sample of that step that intersect the driving corridor (the path from the ego's progress to
``max target speed x output horizon`` ahead, widened by the ego half width, square caps), whose
centroid projects ahead of the ego's progress; the nearest one is the lead. Red-light connectors
are static obstacles. Nothing ahead: the end of the path (IDM stops there).

Corridor tests and distances are computed in each path's Frenet frame (arc length, lateral
offset), on the forecast boxes' corners projected onto the path once per call: an object is in
the corridor when its projected outline meets the strip ``|lateral| <= half width``; its distance
is the arc-length gap from the ego's front bumper to the first part of the object inside that
strip (PDM uses the shapely distance between the ego footprint and the object polygon).

Step 1: PDM copies the lead state of step 0 at the first (odd) step, and that state is still all
zeros, so every moving ego brakes at ``-decel_max`` for the first 0.1 s of every proposal
(pdm_nuplan_facts.md A.7, quirk). Here the lead is searched at step 1 as well (from the current
state, forecast sample 0); ``zero_first_lead: true`` restores PDM's behaviour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from sah_cli.geometry import Array, box_corners, frozen_scalars
from sah_cli.planners.pdm.config import IDMPolicyConfig
from sah_cli.planners.pdm.forecast import Forecast
from sah_cli.planners.pdm.path import Path
from sah_cli.sim.types import PACIFICA, VehicleParameters

_NO_OBJECT = -(10**9)


def proposal_paths(centerline: Path, lateral_offsets: tuple[float, ...]) -> list[Path]:
    """The centerline followed by its parallel paths at ``lateral_offsets`` (+ = left) [m]."""
    return [centerline] + [centerline.offset(d) for d in lateral_offsets]


def target_speeds(speed_limit: float, cfg: IDMPolicyConfig) -> Array:
    """``[n_policies]`` IDM target speeds: fractions of the limit (of the fallback when there is none)."""
    limit = speed_limit if np.isfinite(speed_limit) and speed_limit > 0 else cfg.fallback_target_velocity
    return np.asarray(cfg.speed_limit_fractions) * limit


def proposal_grid(n_paths: int, policies: Array) -> tuple[np.ndarray, Array]:
    """Path and target speed of every proposal: ``i = lateral * n_policies + longitudinal``.

    Returns:
        ``path_of [n_paths * n_policies]`` and ``target [n_paths * n_policies]`` [m/s].
    """
    policies = np.asarray(policies, dtype=np.float64)
    index = np.arange(n_paths * len(policies))
    return index // len(policies), policies[index % len(policies)]


@dataclass(frozen=True, eq=False)
class LeadCandidates:
    """Corridor objects per path ``L`` and forecast sample ``J``, padded to ``C`` (all ``[L, J, C]``).

    Attributes:
        s: centroid progress along the path (``inf`` for padding).
        gap_start: first progress of the object's part inside the corridor strip [m].
        speed, yaw: object speed [m/s] (0 for static objects and red lights) and heading.
        obj: forecast object index; red lights are ``-1 - r``; padding ``-10**9``.
        is_agent: vehicle, pedestrian or bicycle.
    """

    s: np.ndarray
    gap_start: np.ndarray
    speed: np.ndarray
    yaw: np.ndarray
    obj: np.ndarray
    is_agent: np.ndarray


def strip_extent(s: Array, l: Array, half_width: float) -> tuple[Array, Array, np.ndarray]:
    """Arc-length extent of closed outlines inside the strip ``|l| <= half_width``.

    Args:
        s, l: ``[..., V]`` Frenet coordinates of outlines of ``V`` vertices (closed implicitly).
    Returns:
        (first s, last s, whether the outline meets the strip), each ``[...]``.
    """
    nxt = np.r_[1:s.shape[-1], 0]
    s_next, l_next = s[..., nxt], l[..., nxt]
    inside = np.abs(l) <= half_width
    lo = np.where(inside, s, np.inf).min(axis=-1)
    hi = np.where(inside, s, -np.inf).max(axis=-1)
    for edge in (half_width, -half_width):
        da, db = l - edge, l_next - edge
        crosses = da * db < 0.0
        x = s + da / np.where(crosses, da - db, 1.0) * (s_next - s)
        lo = np.minimum(lo, np.where(crosses, x, np.inf).min(axis=-1))
        hi = np.maximum(hi, np.where(crosses, x, -np.inf).max(axis=-1))
    return lo, hi, lo < np.inf


def red_light_extents(paths: list[Path], offsets: Array, polygon, half_width: float
                      ) -> tuple[Array, Array, np.ndarray, Array]:
    """A red-light connector's extent in the corridor strip of every path: (first s, last s, meets the
    strip, centroid progress), each ``[L]``. Depends only on the (fixed) paths: cacheable."""
    centre = paths[0]
    ring = np.asarray(polygon.exterior.coords)[:-1]
    _, kl, kseg, kfrac = centre.frenet(ring)
    _, _, cseg, cfrac = centre.frenet(np.asarray(shapely.get_coordinates(polygon.centroid)))
    sp = np.stack([path.s_at(kseg, kfrac) for path in paths])
    lo, hi, valid = strip_extent(sp, kl[None] - offsets[:, None], half_width)
    return lo, hi, valid, np.array([float(path.s_at(cseg, cfrac)[0]) for path in paths])


def lead_candidates(paths: list[Path], offsets: Array, s0: Array, corridor_length: float, forecast: Forecast,
                    n_samples: int, half_width: float, red_cache: dict | None = None) -> LeadCandidates:
    """The corridor objects of every path at forecast samples ``0 .. n_samples - 1``.

    Args:
        paths: centerline first, then its offsets by ``offsets [L]`` (``offsets[0] = 0``).
        s0: ``[L]`` ego progress on each path [m]; the corridor is ``[s0 - hw, s0 + length + hw]``.
        corridor_length: [m].
        half_width: ego half width [m].
        red_cache: optional ``{connector id: red_light_extents(...)}`` kept by the caller while the
            paths do not change.
    """
    centre = paths[0]
    n_l = len(paths)
    n_j = min(n_samples, forecast.num_samples)
    reach = float(np.max(np.abs(offsets))) + half_width
    lo_c, hi_c = float(s0[0]) - 20.0, float(s0[0]) + 1.5 * corridor_length + 20.0
    rows = []  # (path, sample, s, gap_start, speed, yaw, obj, is_agent)
    if forecast.num_objects:
        radius = np.hypot(forecast.half_length, forecast.half_width)
        # prefilter: objects whose straight forecast track passes near the path window
        verts, gap = centre.coarse_vertices(lo_c, hi_c)
        swept = _segment_distance(verts, forecast.centres[0], forecast.centres[n_j - 1]).min(axis=0)
        objs = np.flatnonzero(swept <= reach + radius + 0.5 * gap + 1.0)
        ctr = forecast.centres[:n_j, objs]  # Shape: (J, M', 2)
        _, cl, cseg, cfrac = centre.frenet(ctr, lo_c, hi_c)
        jj, mk = np.nonzero(np.abs(cl) <= reach + radius[objs][None] + 1.0)
        mm = objs[mk]
        cseg, cfrac = cseg[jj, mk], cfrac[jj, mk]
        if len(jj):
            corners = box_corners(ctr[jj, mk, 0], ctr[jj, mk, 1], forecast.yaw[mm], 2.0 * forecast.half_length[mm],
                                  2.0 * forecast.half_width[mm])  # Shape: (K, 4, 2)
            # corners: search a few segments around the arc length predicted from the box centre's
            # projection and the path tangent there
            h = centre.heading[cseg]
            ds = ((corners[..., 0] - ctr[jj, mk, 0][:, None]) * np.cos(h)[:, None]
                  + (corners[..., 1] - ctr[jj, mk, 1][:, None]) * np.sin(h)[:, None])
            guess = centre.segment_at(centre.s_at(cseg, cfrac)[:, None] + ds)
            _, kl, kseg, kfrac = centre.frenet(corners, lo_c, hi_c, hint=guess, span=3)
            # Shape: (L, K, 4) corner coordinates in every path's frame.
            sp = np.stack([path.s_at(kseg, kfrac) for path in paths])
            lo, hi, valid = strip_extent(sp, kl[None] - offsets[:, None, None], half_width)
            ok = valid & (hi >= (s0 - half_width)[:, None]) & (lo <= (s0 + corridor_length + half_width)[:, None])
            pp, sel = np.nonzero(ok)
            s_cent = np.stack([path.s_at(cseg, cfrac) for path in paths])[pp, sel]
            rows.append((pp, jj[sel], s_cent, lo[pp, sel], forecast.speed[mm[sel]], forecast.yaw[mm[sel]], mm[sel],
                         forecast.is_agent[mm[sel]]))
    for r, (cid, poly) in enumerate(zip(forecast.red_light_ids, forecast.red_light_polygons)):
        ext = red_cache.get(cid) if red_cache is not None else None
        if ext is None:
            ext = red_light_extents(paths, offsets, poly, half_width)
            if red_cache is not None:
                red_cache[cid] = ext
        lo, hi, valid, s_cent = ext
        ok = valid & (hi >= s0 - half_width) & (lo <= s0 + corridor_length + half_width)
        for p in np.flatnonzero(ok):
            rows.append((np.full(n_j, p), np.arange(n_j), np.full(n_j, s_cent[p]), np.full(n_j, lo[p]),
                         np.zeros(n_j), np.zeros(n_j), np.full(n_j, -1 - r), np.zeros(n_j, bool)))
    if rows:
        cols = [np.concatenate(c) for c in zip(*rows)]
    else:
        cols = [np.zeros(0, np.int64)] * 2 + [np.zeros(0)] * 4 + [np.zeros(0, np.int64), np.zeros(0, bool)]
    p, j = cols[0].astype(np.int64), cols[1].astype(np.int64)
    cell = p * n_j + j
    order = np.argsort(cell, kind="stable")
    cell = cell[order]
    counts = np.bincount(cell, minlength=n_l * n_j)
    n_c = max(int(counts.max()) if len(counts) else 0, 1)
    slot = np.arange(len(cell)) - (np.cumsum(counts) - counts)[cell]
    shape = (n_l, n_j, n_c)

    def pack(values, fill, dtype):
        out = np.full(shape, fill, dtype=dtype)
        out.reshape(-1, n_c)[cell, slot] = values[order]
        return out

    return LeadCandidates(
        s=pack(cols[2], np.inf, np.float64), gap_start=pack(cols[3], np.inf, np.float64),
        speed=pack(cols[4], 0.0, np.float64), yaw=pack(cols[5], 0.0, np.float64),
        obj=pack(cols[6], _NO_OBJECT, np.int64), is_agent=pack(cols[7], False, bool),
    )


def _segment_distance(points: Array, a: Array, b: Array) -> Array:
    """``[P, M]`` distance from points ``[P, 2]`` to segments ``a -> b`` (``[M, 2]`` each)."""
    d = b - a
    len2 = np.maximum((d * d).sum(axis=1), 1e-12)
    px, py = points[:, None, 0] - a[None, :, 0], points[:, None, 1] - a[None, :, 1]
    t = np.minimum(np.maximum((px * d[None, :, 0] + py * d[None, :, 1]) / len2, 0.0), 1.0)
    return np.hypot(px - t * d[None, :, 0], py - t * d[None, :, 1])


@dataclass(frozen=True, eq=False)
class IDMRollout:
    """Unrolled proposals: progress and speed ``[P, K + 1]``, poses ``[P, K + 1, 3]``.

    ``agents_ahead`` and ``red_light_ahead`` are what SAH-Drive's decision reads from its rule step
    (sah_drive_facts.md 1.3): the largest number of agents (vehicles, pedestrians, bicycles) in a
    proposal's corridor ahead of its progress, over all proposals and lead-update steps; and
    whether, for some proposal at some lead-update step, the nearest object ahead is a red light.
    """

    progress: np.ndarray
    speed: np.ndarray
    poses: np.ndarray
    lead_object: int | None  # nearest agent ahead of the centerline proposals at the second step
    agents_ahead: int = 0
    red_light_ahead: bool = False


def unroll_idm(paths: list[Path], path_of: np.ndarray, s0: Array, v0: float, targets: Array,
               cands: LeadCandidates, num_steps: int, dt: float, sample_every: int, cfg: IDMPolicyConfig,
               params: VehicleParameters = PACIFICA) -> IDMRollout:
    """Unroll ``P`` IDM proposals for ``num_steps`` steps, all at once.

    IDM (Treiber et al. 2000) with PDM's constants: ``s* = s0 + v T + v (v - v_lead) / (2 sqrt(a b))``,
    gap ``max(x_lead - x - l_rear, s0)``, ``dv/dt = a (1 - (v / v0)^delta - (s* / gap)^2)`` clipped to
    ``[-b, a]``, forward Euler; the speed is not clamped at 0.

    Args:
        paths: the proposal paths; ``path_of [P]`` the path of each proposal.
        s0: ``[L]`` ego progress on each path; v0: ego longitudinal speed [m/s].
        targets: ``[P]`` IDM target speeds [m/s].
        cands: corridor objects per path and sample (:func:`lead_candidates`).
        sample_every: forecast sample of step ``k`` is ``k // sample_every``.
    """
    n_p = len(path_of)
    n_j = cands.s.shape[1]
    lengths = np.array([p.length for p in paths])
    path_len = lengths[path_of]
    # one heading table for all paths: path i occupies arc lengths [base_i, base_i + length_i]
    bases = np.concatenate([[0.0], np.cumsum(lengths + 10.0)[:-1]])
    s_table = np.concatenate([p.s + b for p, b in zip(paths, bases)])
    h_table = np.concatenate([p.heading for p in paths])
    base = bases[path_of]
    # Shape: (J, P, C) candidates of each proposal's path, per sample contiguous.
    c_s = np.ascontiguousarray(cands.s[path_of].transpose(1, 0, 2))
    c_gap = np.ascontiguousarray((cands.gap_start[path_of] - params.front_length).transpose(1, 0, 2))
    c_speed = np.ascontiguousarray((cands.speed * cands.is_agent)[path_of].transpose(1, 0, 2))  # 0: static
    c_yaw = np.ascontiguousarray(cands.yaw[path_of].transpose(1, 0, 2))
    c_agent = np.ascontiguousarray(cands.is_agent[path_of].transpose(1, 0, 2))
    c_red = np.ascontiguousarray(((cands.obj < 0) & (cands.obj != _NO_OBJECT))[path_of].transpose(1, 0, 2))
    prog = np.empty((num_steps + 1, n_p))
    speed = np.empty((num_steps + 1, n_p))
    prog[0] = s0[path_of]
    speed[0] = v0
    lead_x = np.zeros(n_p)  # lead progress minus the lead's rear length
    lead_v = np.zeros(n_p)
    a, b, s_min, headway = cfg.accel_max, cfg.decel_max, cfg.min_gap, cfg.headway
    inv_root = 1.0 / (2.0 * np.sqrt(a * b))
    inv_target = 1.0 / np.maximum(targets, 1e-6)
    even = float(cfg.exponent).is_integer() and int(cfg.exponent) % 2 == 0  # then (v / v0)^delta needs no abs
    rows = np.arange(n_p)
    end_x = path_len - params.length / 2.0
    on_centre = path_of == 0
    lead_object = None
    # the lead-update steps, and per update the forecast sample and the chosen candidate (for the
    # agents-ahead count and the red-light flag, evaluated once after the loop)
    updates = [k for k in range(1, num_steps + 1)
               if k % cfg.lead_update_rate == 0 or (k == 1 and not cfg.zero_first_lead)]
    upd_j = np.array([min(k // sample_every, n_j - 1) for k in updates], dtype=np.int64)
    upd_c = np.zeros((len(updates), n_p), dtype=np.int64)
    upd_has = np.zeros((len(updates), n_p), dtype=bool)
    next_update, u = (updates[0] if updates else -1), 0
    # per-step scratch rows: the IDM step below computes, element by element, exactly
    # ratio = (s_min + v (headway + (v - lead_v) / (2 sqrt(a b)))) / max(lead_x - s, s_min),
    # acc = a (1 - (v / v0)^delta - ratio^2), s' = s + dt v, v' = v + dt clip(acc, -b, a)
    num, den = np.empty(n_p), np.empty(n_p)
    # the constants as 0-d arrays (on 15-wide rows numpy's Python-float overhead is the cost)
    c_inv_root, c_headway, c_s_min, c_one, c_a, c_neg_b, c_dt, c_zero, c_inf, c_tiny = frozen_scalars(
        inv_root, headway, s_min, 1.0, a, -b, dt, 0.0, np.inf, 1e-5)
    for k in range(1, num_steps + 1):
        s, v = prog[k - 1], speed[k - 1]
        if k == next_update:
            j = int(upd_j[u])
            s_col = s[:, None]
            # only objects ahead of the ego's progress; gap from the front bumper
            gap = _corridor_gaps(c_s[j], c_gap[j], s_col, c_zero, c_inf)
            c = np.argmin(gap, axis=1)
            g = gap[rows, c]
            has = g < c_inf
            heading = np.interp(np.minimum(np.maximum(s, c_tiny), path_len) + base, s_table, h_table)
            lead_x = np.where(has, s + g, end_x)
            lead_v = np.where(has, c_speed[j, rows, c] * np.cos(c_yaw[j, rows, c] - heading), c_zero)
            upd_c[u], upd_has[u] = c, has
            if k == 2:
                lead_object = _nearest_agent(gap[on_centre], cands.obj[0, j], cands.is_agent[0, j])
            u += 1
            next_update = updates[u] if u < len(updates) else -1
        elif k == 1:  # PDM's step-1 quirk: the lead state is still all zeros
            lead_x, lead_v = np.zeros(n_p), np.zeros(n_p)
        np.subtract(v, lead_v, out=num)
        num *= c_inv_root
        num += c_headway
        num *= v
        num += c_s_min
        np.subtract(lead_x, s, out=den)
        np.maximum(den, c_s_min, out=den)
        num /= den  # ratio
        free = (v * inv_target) ** cfg.exponent if even else np.abs(v * inv_target) ** cfg.exponent
        np.subtract(c_one, free, out=free)
        num *= num
        free -= num
        free *= c_a  # acc
        np.multiply(v, c_dt, out=prog[k])
        prog[k] += s
        np.maximum(free, c_neg_b, out=free)
        np.minimum(free, c_a, out=free)
        free *= c_dt
        np.add(v, free, out=speed[k])
    agents_ahead, red_ahead = 0, False
    if updates:
        # Shape: (U, P, C) the gaps of every update step again, vectorised: objects ahead count
        s_upd = prog[np.array(updates) - 1][:, :, None]
        ahead = np.isfinite(_corridor_gaps(c_s[upd_j], c_gap[upd_j], s_upd, c_zero, c_inf))
        agents_ahead = int((ahead & c_agent[upd_j]).sum(axis=2).max(initial=0))
        red_ahead = bool((upd_has & c_red[upd_j[:, None], rows[None, :], upd_c]).any())
    prog, speed = prog.T.copy(), speed.T.copy()
    poses = np.empty((n_p, num_steps + 1, 3))
    for i in range(len(paths)):
        idx = np.flatnonzero(path_of == i)
        if len(idx):
            poses[idx] = paths[i].interpolate(prog[idx])
    return IDMRollout(prog, speed, poses, lead_object, agents_ahead, red_ahead)


def _corridor_gaps(c_s: Array, c_gap: Array, s: Array, zero: Array, inf: Array) -> Array:
    """Gap [m] from the front bumper (progress ``s``, broadcast against the candidates) to every
    corridor candidate ahead of it (arc length ``c_s``, gap start ``c_gap``); ``inf`` behind."""
    return np.where(c_s > s, np.maximum(c_gap - s, zero), inf)


def _nearest_agent(gap: Array, obj: np.ndarray, is_agent: np.ndarray) -> int | None:
    """Forecast index of the agent with the smallest finite gap over ``gap [P0, C]``, or None."""
    if gap.size == 0:
        return None
    g = np.where(is_agent[None, :], gap, np.inf)
    flat = int(np.argmin(g))
    if not np.isfinite(g.flat[flat]):
        return None
    return int(obj[flat % g.shape[1]])
