"""PDM stage 6: scoring simulated proposals, PDM-Closed's scorer and the kernels it shares with SAH's.

Re-implements PDM's ``PDMScorer`` (pdm_nuplan_facts.md A.11) on whole batches ``[N, T, S]``:

- ego areas (multiple lanes, non-drivable, oncoming traffic) from the 4 corners and the centre of
  every footprint against the local drivable polygons (:mod:`sah_cli.planners.pdm.drivable`);
- no at-fault collision and TTC from one batched box search against the forecast
  (:func:`~sah_cli.planners.pdm.collision.box_hits`): step ``k`` (plus a look-ahead of ``o``
  steps for TTC, the ego box moved along its heading at its speed) is compared with forecast
  sample ``(k + o) // sample_every``. PDM walks the steps in order and ignores an object for the
  rest of a proposal once it was hit without fault (without infraction for TTC); so only the
  first hit of each (proposal, object) decides, which is what is classified here;
- drivable area, driving direction (longest run of centre displacement in oncoming traffic),
  progress along the centerline, comfort (:mod:`sah_cli.planners.pdm.comfort`);
- score = (no collision x drivable x direction) x (5 progress + 5 TTC + 2 comfort) / 12, with
  progress multiplied by the multiplicative product and normalised by the batch maximum (all 1
  when that maximum is below 0.1 m, except the proposals whose product is 0).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np
import shapely

from sah_cli.geometry import Array, wrap_angle
from sah_cli.map.model import RoadMap
from sah_cli.planners.pdm.collision import box_hits, first_per_group, obb_overlap
from sah_cli.planners.pdm.comfort import is_comfortable
from sah_cli.planners.pdm.config import DEFAULT_PDM_SCORER, PDMScorerConfig, SAHScorerConfig
from sah_cli.planners.pdm.drivable import DrivableArea, EgoAreas
from sah_cli.planners.pdm.forecast import Forecast
from sah_cli.planners.pdm.path import Path
from sah_cli.sim.types import PACIFICA, VehicleParameters
from sah_cli.types import StateIdx

S = StateIdx

_INTERSECTIONS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def intersection_area(road_map: RoadMap):
    """The prepared union of the map's intersection polygons (cached per map), or None."""
    if road_map in _INTERSECTIONS:
        return _INTERSECTIONS[road_map]
    area = shapely.union_all(list(road_map.intersections.values())) if road_map.intersections else None
    if area is not None:
        shapely.prepare(area)
    _INTERSECTIONS[road_map] = area
    return area


@dataclass(frozen=True, eq=False)
class ScoringContext:
    """What a scorer needs besides the proposals: computed once per planner call.

    Attributes:
        ego_state: ``[S]`` the current ego state.
        forecast: the objects' forecast (sample ``k // sample_every`` for step ``k``).
        drivable: the drivable polygons near the ego.
        centerline: the route centerline (progress is measured along it).
        lanes_on_route: ids of the route lanes.
        road_map: the map (intersections, lane centerlines).
        speed_limit: speed limit of the ego's lane [m/s] (nan: none).
        lead_object: index into the forecast of the agent ahead of the ego (SAH proximity), or None.
        progress_window: arc-length window of ``centerline`` searched for projections [m].
        dt: step of the proposals [s].
    """

    ego_state: np.ndarray
    forecast: Forecast
    drivable: DrivableArea
    centerline: Path
    lanes_on_route: frozenset[int]
    road_map: RoadMap
    speed_limit: float = float("nan")
    lead_object: int | None = None
    progress_window: tuple[float, float] = (-np.inf, np.inf)
    dt: float = 0.1
    vehicle: VehicleParameters = PACIFICA


@dataclass(frozen=True, eq=False)
class ScoreResult:
    """Scores of ``N`` proposals.

    Attributes:
        scores: ``[N]`` final scores (PDM: [0, 1]; SAH: [0, scale]).
        terms: per-term ``[N]`` arrays (multiplicative and weighted metrics, progress normalised).
        collision_step: ``[N]`` first step of an at-fault collision (inf: none).
        ttc_step: ``[N]`` first step of a TTC infraction (inf: none).
    """

    scores: np.ndarray
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    collision_step: np.ndarray | None = None
    ttc_step: np.ndarray | None = None

    @property
    def best(self) -> int:
        """Index of the best proposal (ties: the lowest index, as ``np.argmax``)."""
        return int(np.argmax(self.scores))


# ---------------------------------------------------------------------------------------- kernels
@dataclass(frozen=True, eq=False)
class Footprints:
    """Ego boxes of simulated states ``[N, T, S]`` (all ``[N, T]`` unless noted)."""

    rear_x: np.ndarray
    rear_y: np.ndarray
    yaw: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    speed: np.ndarray
    centre_x: np.ndarray
    centre_y: np.ndarray
    half_length: float
    half_width: float
    front_length: float  # rear axle -> front bumper [m]

    @staticmethod
    def of(states: Array, params: VehicleParameters = PACIFICA) -> Footprints:
        yaw = states[..., S.YAW]
        c, s = np.cos(yaw), np.sin(yaw)
        d = params.rear_axle_to_center
        return Footprints(states[..., S.X], states[..., S.Y], yaw, c, s, np.hypot(states[..., S.VX], states[..., S.VY]),
                          states[..., S.X] + d * c, states[..., S.Y] + d * s, params.length / 2, params.width / 2,
                          params.front_length)

    @property
    def centres(self) -> Array:
        """``[N, T, 2]``."""
        return np.stack([self.centre_x, self.centre_y], axis=-1)

    def corners(self, reduction: float = 0.0) -> Array:
        """``[N, T, 4, 2]`` corners (front-left, front-right, rear-right, rear-left), length and
        width each reduced by ``reduction`` [m]."""
        hl, hw = self.half_length - reduction / 2, self.half_width - reduction / 2
        lon = np.array([hl, hl, -hl, -hl])
        lat = np.array([hw, -hw, -hw, hw])
        c, s = self.cos[..., None], self.sin[..., None]
        return np.stack([self.centre_x[..., None] + c * lon - s * lat,
                         self.centre_y[..., None] + s * lon + c * lat], axis=-1)


def ego_areas(fp: Footprints, drivable: DrivableArea, reduction: float = 0.0) -> EgoAreas:
    """Ego-area flags ``[N, T]`` of footprints (length and width reduced for the map checks)."""
    return drivable.ego_areas(fp.corners(reduction), fp.centres)


def _angle_to(fp: Footprints, n: np.ndarray, t: np.ndarray, ox: Array, oy: Array) -> Array:
    """|angle| [deg] between the ego heading and the direction rear axle -> object centre."""
    bearing = np.arctan2(oy - fp.rear_y[n, t], ox - fp.rear_x[n, t])
    return np.degrees(np.abs(wrap_angle(fp.yaw[n, t] - bearing)))


@dataclass(frozen=True, eq=False)
class Hits:
    """Overlaps of ego boxes (step ``t``, look-ahead offset index ``o``) with forecast objects ``m``."""

    n: np.ndarray
    t: np.ndarray
    o: np.ndarray
    m: np.ndarray
    sample: np.ndarray  # forecast sample of each hit
    offsets: tuple[int, ...]


def find_hits(fp: Footprints, forecast: Forecast, offsets: tuple[int, ...], min_speed: float, dt: float) -> Hits:
    """Every overlap of the ego boxes moved ``o * dt`` s ahead at ``max(speed, min_speed)``, ``o`` in offsets."""
    n_t = fp.cos.shape[1]
    off = np.asarray(offsets, dtype=np.int64)
    shift = np.maximum(fp.speed, min_speed)[..., None] * (off * dt)  # Shape: (N, T, O)
    ex = fp.centre_x[..., None] + fp.cos[..., None] * shift
    ey = fp.centre_y[..., None] + fp.sin[..., None] * shift
    sample = forecast.sample_index(np.arange(n_t)[:, None] + off[None, :])  # Shape: (T, O)
    ctr = forecast.centres[sample]  # Shape: (T, O, M, 2)
    n, t, o, m = box_hits(ex, ey, fp.cos, fp.sin, fp.half_length, fp.half_width, ctr[..., 0], ctr[..., 1],
                          forecast.cos, forecast.sin, forecast.half_length, forecast.half_width)
    return Hits(n, t, o, m, sample[t, o], tuple(int(x) for x in offsets))


def no_at_fault_collision(fp: Footprints, areas: EgoAreas, forecast: Forecast, hits: Hits,
                          cfg: PDMScorerConfig | SAHScorerConfig) -> tuple[Array, Array]:
    """nuPlan's at-fault collision classification on the first hit of every (proposal, object).

    Returns:
        score ``[N]`` (1; 0.5 for a static object; 0 for an agent) and the first at-fault step ``[N]``.
    """
    n_prop = fp.cos.shape[0]
    score, step = np.ones(n_prop), np.full(n_prop, np.inf)
    zero = hits.offsets.index(0)
    sel = hits.o == zero
    n, t, m, j = hits.n[sel], hits.t[sel], hits.m[sel], hits.sample[sel]
    first = first_per_group(n * max(forecast.num_objects, 1) + m, t)
    n, t, m, j = n[first], t[first], m[first], j[first]
    if len(n) == 0:
        return score, step
    ox, oy = forecast.centres[j, m, 0], forecast.centres[j, m, 1]
    stopped_ego = fp.speed[n, t] <= cfg.collision_stopped_speed
    stopped_track = ~forecast.is_agent[m] | (forecast.speed[m] <= cfg.collision_stopped_speed)
    behind = _angle_to(fp, n, t, ox, oy) > cfg.behind_angle_deg
    # the front bumper (front-left -> front-right corner) as a box of zero length
    bx = fp.rear_x[n, t] + fp.front_length * fp.cos[n, t]
    by = fp.rear_y[n, t] + fp.front_length * fp.sin[n, t]
    front = obb_overlap(ox - bx, oy - by, fp.cos[n, t], fp.sin[n, t], 0.0, fp.half_width,
                        forecast.cos[m], forecast.sin[m], forecast.half_length[m], forecast.half_width[m])
    lateral_fault = areas.multiple_lanes[n, t] | areas.non_drivable[n, t]
    at_fault = ~stopped_ego & (stopped_track | (~behind & (front | lateral_fault)))
    value = np.where(forecast.is_agent[m], 0.0, 0.5)
    np.minimum.at(score, n[at_fault], value[at_fault])
    np.minimum.at(step, n[at_fault], t[at_fault].astype(np.float64))
    return score, step


def time_to_collision(fp: Footprints, areas: EgoAreas, forecast: Forecast, hits: Hits, road_map: RoadMap,
                      cfg: PDMScorerConfig | SAHScorerConfig) -> tuple[Array, Array]:
    """PDM's TTC on the first hit of every (proposal, object) over (step, look-ahead).

    Returns:
        score ``[N]`` (0 on an infraction, else 1) and the first infraction step ``[N]``.
    """
    n_prop = fp.cos.shape[0]
    score, step = np.ones(n_prop), np.full(n_prop, np.inf)
    ttc_o = np.array([hits.offsets.index(o) for o in cfg.ttc_offsets])
    sel = np.isin(hits.o, ttc_o)
    if cfg.ttc_stopped_speed is not None:
        sel &= fp.speed[hits.n, hits.t] >= cfg.ttc_stopped_speed
    n, t, o, m, j = hits.n[sel], hits.t[sel], hits.o[sel], hits.m[sel], hits.sample[sel]
    first = first_per_group(n * max(forecast.num_objects, 1) + m, t * len(hits.offsets) + o)
    n, t, m, j = n[first], t[first], m[first], j[first]
    if len(n) == 0:
        return score, step
    angle = _angle_to(fp, n, t, forecast.centres[j, m, 0], forecast.centres[j, m, 1])
    risky = areas.multiple_lanes[n, t] | areas.non_drivable[n, t]
    junction = intersection_area(road_map)
    if junction is not None:
        risky |= shapely.contains_xy(junction, fp.rear_x[n, t], fp.rear_y[n, t])
    infraction = (angle < cfg.ahead_angle_deg) | (risky & (angle <= cfg.behind_angle_deg))
    score[n[infraction]] = 0.0
    np.minimum.at(step, n[infraction], t[infraction].astype(np.float64))
    return score, step


def drivable_area_compliance(areas: EgoAreas, all_offroad_is_compliant: bool = False) -> Array:
    """``[N]`` 0 where some footprint corner leaves the drivable polygons, else 1."""
    off = areas.non_drivable.any(axis=1)
    out = np.where(off, 0.0, 1.0)
    if all_offroad_is_compliant and off.all():
        out[:] = 1.0
    return out


def driving_direction_compliance(centres: Array, oncoming: np.ndarray, compliance: float, violation: float) -> Array:
    """``[N]`` from the longest contiguous centre displacement in oncoming traffic: < compliance -> 1,
    < violation -> 0.5, else 0.

    Args:
        centres: ``[N, T, 2]``; oncoming: ``[N, T]``.
    """
    n_prop, n_t = oncoming.shape
    disp = np.zeros((n_prop, n_t))
    disp[:, 1:] = np.hypot(*np.diff(centres, axis=1).transpose(2, 0, 1))
    disp[~oncoming] = 0.0
    run = np.zeros((n_prop, n_t), dtype=np.int64)
    run[:, 1:] = np.cumsum(oncoming[:, 1:] != oncoming[:, :-1], axis=1)
    sums = np.bincount((run + np.arange(n_prop)[:, None] * n_t).ravel(), weights=disp.ravel(),
                       minlength=n_prop * n_t).reshape(n_prop, n_t)
    worst = sums.max(axis=1)
    return np.where(worst < compliance, 1.0, np.where(worst < violation, 0.5, 0.0))


def progress_along(centres: Array, centerline: Path, window: tuple[float, float], clip: bool) -> Array:
    """``[N]`` arc length along the centerline from the first to the last centre [m]."""
    ends = np.stack([centres[:, 0], centres[:, -1]], axis=1)
    s = centerline.project(ends, *window)
    raw = s[:, 1] - s[:, 0]
    return np.maximum(raw, 0.0) if clip else raw


def normalise_progress(raw: Array, multiplicative: Array, threshold: float) -> Array:
    """Progress x multiplicative product, divided by its batch maximum (A.11, item 4)."""
    gated = raw * multiplicative
    best = float(gated.max()) if len(gated) else 0.0
    if best > threshold:
        return gated / best
    out = np.ones(len(gated))
    out[multiplicative == 0.0] = 0.0
    return out


def check_states(states: Array) -> Array:
    """The scorers' input check: ``states`` as a float64 ``[N, T >= 2, S]`` array, else ValueError."""
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 3 or states.shape[1] < 2 or states.shape[2] < len(S):
        raise ValueError(f"scorer: states must be [N, T >= 2, {len(S)}], got {states.shape}")
    return states


# ---------------------------------------------------------------------------------------- PDM
class PDMScorer:
    """PDM-Closed's scorer (module docstring); one :meth:`score` per planner call."""

    name = "pdm"

    def __init__(self, cfg: PDMScorerConfig = DEFAULT_PDM_SCORER) -> None:
        self.cfg = cfg

    def score(self, states: Array, ctx: ScoringContext) -> ScoreResult:
        """Score simulated proposals.

        Args:
            states: ``[N, T, S]`` simulated states (row 0 = now), spacing ``ctx.dt``.
            ctx: the per-call context.
        Returns:
            The scores in [0, 1] and every term.
        """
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
        multiplicative = no_collision * drivable * direction
        raw = progress_along(centres, ctx.centerline, ctx.progress_window, cfg.clip_progress)
        progress = normalise_progress(raw, multiplicative, cfg.progress_distance_threshold)
        ttc, ttc_step = time_to_collision(fp, areas, ctx.forecast, hits, ctx.road_map, cfg)
        comfort = is_comfortable(states, ctx.dt, cfg.comfort)
        weights = cfg.progress_weight + cfg.ttc_weight + cfg.comfort_weight
        weighted = (cfg.progress_weight * progress + cfg.ttc_weight * ttc + cfg.comfort_weight * comfort) / weights
        terms = {"no_at_fault_collision": no_collision, "drivable_area": drivable, "driving_direction": direction,
                 "progress_raw": raw, "progress": progress, "ttc": ttc, "comfort": comfort}
        return ScoreResult(multiplicative * weighted, terms, collision_step, ttc_step)
