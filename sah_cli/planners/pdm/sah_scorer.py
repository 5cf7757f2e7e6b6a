"""PDM stage 6, SAH-Drive's variant of the scorer (sah_drive_facts.md 1.4).

Differences from :class:`~sah_cli.planners.pdm.scorer.PDMScorer`:

- multiplicative metrics (no at-fault collision, drivable area, driving direction at 6 / 12 m,
  speed limit) only gate the progress term; they do not multiply the score;
- the map checks use the ego box with length and width reduced by 0.3 sqrt(2) m; when every
  proposal leaves the drivable area, all count as compliant;
- TTC projects the box at ``max(speed, 1.5 m/s)`` and never skips stopped steps;
- two more weighted terms: lane following (distance and heading to the nearest on-route lane
  centerline at every 5th state) and proximity (distance to the lead agent at 0, 1, 2, 3, 4 s);
- score = 100 x (4 progress + 5 TTC + 1 comfort + 1 lane following + 5 proximity) / 16, with
  progress normalised over the whole scored batch (so PDM and diffusion proposals scored together
  are relative to each other).
"""

from __future__ import annotations

import numpy as np

from sah_cli.geometry import Array
from sah_cli.planners.pdm.collision import obb_distance
from sah_cli.planners.pdm.comfort import is_comfortable
from sah_cli.planners.pdm.config import DEFAULT_SAH_SCORER, SAHScorerConfig
from sah_cli.planners.pdm.scorer import (Footprints, ScoreResult, ScoringContext, check_states,
                                         driving_direction_compliance, drivable_area_compliance, ego_areas,
                                         find_hits, no_at_fault_collision, normalise_progress, progress_along,
                                         time_to_collision)
from sah_cli.types import StateIdx

S = StateIdx


def speed_limit_compliance(speed: Array, limit: float, dt: float, max_overspeed: float) -> Array:
    """``[N]`` 1 - sum(overspeed) dt / (max_overspeed x horizon), clipped at 0 (1 without a limit)."""
    n_prop, n_t = speed.shape
    if not np.isfinite(limit):
        return np.ones(n_prop)
    over = np.maximum(speed - limit, 0.0).sum(axis=1) * dt
    return np.maximum(1.0 - over / (max_overspeed * (n_t - 1) * dt), 0.0)


def _displacement_heading(xy: Array) -> Array:
    """Heading ``[..., K]`` of each point from the displacement to it (the first copies the second)."""
    d = np.diff(xy, axis=-2)
    h = np.arctan2(d[..., 1], d[..., 0])
    return np.concatenate([h[..., :1], h], axis=-1)


def lane_following(states: Array, ctx: ScoringContext, cfg: SAHScorerConfig) -> Array:
    """``[N]`` SAH's lane-following score, the best over the nearby on-route lane centerlines.

    For every ``lane_following_every``-th rear-axle position: position score
    ``clip(D - d, 0, D) / D`` (``d`` distance to the nearest centerline vertex) and heading score
    ``(1 + cos dpsi)`` / 2 at that vertex; the mean of their average over the positions.
    Centerlines with more than ``lane_following_max_vertices`` vertices are subsampled. 0 when
    no on-route lane is near.
    """
    n_prop = states.shape[0]
    lanes = [lid for lid in ctx.drivable.lane_ids if lid in ctx.lanes_on_route]
    if not lanes:
        return np.zeros(n_prop)
    lines = []
    for lid in lanes:
        c = ctx.road_map.lanes[lid].centerline
        if len(c) > cfg.lane_following_max_vertices:
            c = c[:: cfg.lane_following_stride]
        lines.append(c)
    origin = ctx.ego_state[:2]
    traj = states[:, :: cfg.lane_following_every, :2] - origin  # Shape: (N, K, 2)
    traj_heading = _displacement_heading(traj).reshape(-1)
    q = traj.reshape(-1, 2)
    n_v = max(len(c) for c in lines)
    # Shape: (L, V, 2) padded vertices (pads far away) and their headings.
    verts = np.full((len(lines), n_v, 2), 1e7)
    heads = np.zeros((len(lines), n_v))
    for i, c in enumerate(lines):
        verts[i, : len(c)] = c - origin
        heads[i, : len(c)] = _displacement_heading(c)
    k = _nearest_vertices(q, verts)  # Shape: (Q, L)
    lane = np.arange(len(lines))[None, :]
    dist = np.hypot(verts[lane, k, 0] - q[:, 0:1], verts[lane, k, 1] - q[:, 1:2])
    dmax = cfg.max_lane_deviation
    pos = np.clip(dmax - dist, 0.0, dmax) / dmax
    heading = (1.0 + np.cos(heads[lane, k] - traj_heading[:, None])) / 2.0
    per_lane = ((pos + heading) / 2.0).reshape(n_prop, -1, len(lines)).mean(axis=1)
    return per_lane.max(axis=1)


def _nearest_vertices(q: Array, verts: Array, stride: int = 6) -> np.ndarray:
    """``[Q, L]`` index of the vertex of each polyline ``verts [L, V, 2]`` nearest to each point ``q [Q, 2]``.

    Coarse to fine: the nearest of every ``stride``-th vertex, then the vertices around it. Exact
    for points near the polyline (the ones with a non-zero position score); a far point on a
    strongly bent polyline may get a vertex slightly farther than the nearest.
    """
    n_l, n_v = verts.shape[:2]
    coarse = np.arange(0, n_v, stride)
    # Shape: (Q, L, Vc) squared distances to the coarse vertices.
    d2 = (q[:, None, None, 0] - verts[None, :, coarse, 0]) ** 2 + (q[:, None, None, 1] - verts[None, :, coarse, 1]) ** 2
    centre = coarse[np.argmin(d2, axis=2)]
    # Shape: (Q, L, 2 stride + 1) the vertices around the nearest coarse one.
    win = np.clip(centre[..., None] + np.arange(-stride, stride + 1), 0, n_v - 1)
    lane = np.arange(n_l)[None, :, None]
    d2 = (verts[lane, win, 0] - q[:, None, None, 0]) ** 2 + (verts[lane, win, 1] - q[:, None, None, 1]) ** 2
    return np.take_along_axis(win, np.argmin(d2, axis=2)[..., None], axis=2)[..., 0]


def proximity(fp: Footprints, ctx: ScoringContext, cfg: SAHScorerConfig) -> Array:
    """``[N]`` min distance to the lead agent's forecast box at every ``proximity_every``-th step,
    divided by ``min_distance_to_lead`` and clipped to [0, 1] (1 without a lead agent)."""
    n_prop, n_t = fp.cos.shape
    m = ctx.lead_object
    if m is None:
        return np.ones(n_prop)
    fc = ctx.forecast
    steps = np.arange(0, n_t, cfg.proximity_every)
    j = fc.sample_index(steps)
    lead = fc.centres[j, m]  # Shape: (K, 2)
    d = obb_distance(fp.centre_x[:, steps], fp.centre_y[:, steps], fp.cos[:, steps], fp.sin[:, steps],
                     fp.half_length, fp.half_width, lead[None, :, 0], lead[None, :, 1], fc.cos[m], fc.sin[m],
                     fc.half_length[m], fc.half_width[m])
    return np.clip(d.min(axis=1) / cfg.min_distance_to_lead, 0.0, 1.0)


class SAHScorer:
    """SAH-Drive's scorer (module docstring); batches of any size (15 PDM + up to 256 diffusion proposals)."""

    name = "sah"

    def __init__(self, cfg: SAHScorerConfig = DEFAULT_SAH_SCORER) -> None:
        self.cfg = cfg

    def score(self, states: Array, ctx: ScoringContext) -> ScoreResult:
        """Score simulated proposals ``[N, T, S]``; the scores are on a ``[0, cfg.scale]`` scale."""
        cfg = self.cfg
        states = check_states(states)
        fp = Footprints.of(states, ctx.vehicle)
        areas = ego_areas(fp, ctx.drivable, cfg.map_box_reduction)
        offsets = tuple(sorted(set(cfg.ttc_offsets) | {0}))
        hits = find_hits(fp, ctx.forecast, offsets, cfg.ttc_min_speed, ctx.dt)
        no_collision, collision_step = no_at_fault_collision(fp, areas, ctx.forecast, hits, cfg)
        drivable = drivable_area_compliance(areas, cfg.all_offroad_is_compliant)
        centres = fp.centres
        direction = driving_direction_compliance(centres, areas.oncoming, cfg.direction_compliance,
                                                 cfg.direction_violation)
        speed_limit = speed_limit_compliance(fp.speed, ctx.speed_limit, ctx.dt, cfg.max_overspeed)
        multiplicative = no_collision * drivable * direction * speed_limit
        raw = progress_along(centres, ctx.centerline, ctx.progress_window, cfg.clip_progress)
        progress = normalise_progress(raw, multiplicative, cfg.progress_distance_threshold)
        ttc, ttc_step = time_to_collision(fp, areas, ctx.forecast, hits, ctx.road_map, cfg)
        comfort = is_comfortable(states, ctx.dt, cfg.comfort)
        lane = lane_following(states, ctx, cfg)
        near = proximity(fp, ctx, cfg)
        w = np.array([cfg.progress_weight, cfg.ttc_weight, cfg.comfort_weight, cfg.lane_following_weight,
                      cfg.proximity_weight])
        weighted = (w[:, None] * np.stack([progress, ttc, comfort, lane, near])).sum(axis=0) / w.sum()
        terms = {"no_at_fault_collision": no_collision, "drivable_area": drivable, "driving_direction": direction,
                 "speed_limit": speed_limit, "progress_raw": raw, "progress": progress, "ttc": ttc,
                 "comfort": comfort, "lane_following": lane, "proximity": near}
        return ScoreResult(cfg.scale * weighted, terms, collision_step, ttc_step)
