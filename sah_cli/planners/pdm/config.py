"""PDM configuration: every constant of PDM-Closed and of its two scorers as frozen dataclasses.

The values are filled from the plain dicts of ``conf/planner/pdm_closed.yaml`` and
``conf/scorer/{pdm,sah}.yaml`` by :func:`planner_config_from_dict` / :func:`scorer_config_from_dict`.
Unknown keys, wrong types and out-of-range values raise :class:`~sah_cli.types.SahError` naming the
offending key. Defaults are PDM-Closed's published values (pdm_nuplan_facts.md A.0-A.12) and
SAH-Drive's scorer values (sah_drive_facts.md 1.1, 1.4).
"""

from __future__ import annotations

import math
import types
import typing
from collections.abc import Mapping
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from typing import Any, Literal

from sah_cli.types import SahError


def _check(ok: bool, where: str, msg: str) -> None:
    if not ok:
        raise SahError(f"{where}: {msg}")


@dataclass(frozen=True)
class IDMPolicyConfig:
    """PDM's batched IDM (A.7)."""

    speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)  # of the lane speed limit
    fallback_target_velocity: float = 15.0  # [m/s] when the lane has no limit
    min_gap: float = 1.0  # s0 [m]
    headway: float = 1.5  # T [s]
    accel_max: float = 1.5  # a [m/s^2], also the upper clip
    decel_max: float = 3.0  # b [m/s^2], also the lower clip (-b)
    exponent: float = 10.0  # delta (PDM hard-codes 10; the devkit IDM agents use 4)
    lead_update_rate: int = 2  # [steps] the lead is searched at multiples of this, copied in between
    zero_first_lead: bool = False  # True: PDM's step-1 quirk (lead state all zeros at the first step)

    def validate(self, where: str) -> None:
        _check(len(self.speed_limit_fractions) >= 1 and all(f > 0 for f in self.speed_limit_fractions),
               f"{where}.speed_limit_fractions", f"need >= 1 positive fraction, got {self.speed_limit_fractions}")
        for name in ("fallback_target_velocity", "min_gap", "headway", "accel_max", "decel_max", "exponent"):
            _check(getattr(self, name) > 0, f"{where}.{name}", f"must be > 0, got {getattr(self, name)}")
        _check(self.lead_update_rate >= 1, f"{where}.lead_update_rate", f"must be >= 1, got {self.lead_update_rate}")


@dataclass(frozen=True)
class ProposalConfig:
    """Proposal grid and horizons (A.0)."""

    lateral_offsets: tuple[float, ...] = (-1.0, 1.0)  # [m] paths besides the centerline (+ = left)
    proposal_steps: int = 40  # scored horizon [steps] (4 s)
    output_steps: int = 80  # output horizon [steps] (8 s)
    dt: float = 0.1  # [s] proposal = output = simulation interval

    def validate(self, where: str) -> None:
        _check(all(o != 0 for o in self.lateral_offsets), f"{where}.lateral_offsets",
               f"0 is the centerline itself, got {self.lateral_offsets}")
        _check(self.proposal_steps >= 2, f"{where}.proposal_steps", f"must be >= 2, got {self.proposal_steps}")
        _check(self.output_steps >= self.proposal_steps, f"{where}.output_steps",
               f"must be >= proposal_steps ({self.proposal_steps}), got {self.output_steps}")
        _check(self.dt > 0, f"{where}.dt", f"must be > 0, got {self.dt}")


@dataclass(frozen=True)
class RouteConfig:
    """Route correction (A.2) and centerline search (A.4)."""

    search_depth: int = 30  # roadblocks of the route window searched by Dijkstra
    candidate_radius: float = 1.0  # [m] half side of the square around the rear axle for roadblock candidates
    max_heading_error: float = math.pi / 4  # [rad] a candidate lane qualifies below this ...
    max_displacement: float = 3.0  # [m] ... and below this distance to its nearest baseline vertex
    backward_depth: int = 15  # BFS depth from the first route roadblock back to the ego
    forward_depth: int = 30  # BFS depth from the ego to the route, and to fill gaps
    forward_targets: int = 3  # the forward BFS may join the route at one of its first N roadblocks
    loop_overlap_area: float = 1.0  # [m^2] a connector overlapping an earlier one by more ends the route

    def validate(self, where: str) -> None:
        for name in ("search_depth", "backward_depth", "forward_depth", "forward_targets"):
            _check(getattr(self, name) >= 1, f"{where}.{name}", f"must be >= 1, got {getattr(self, name)}")
        for name in ("candidate_radius", "max_heading_error", "max_displacement"):
            _check(getattr(self, name) > 0, f"{where}.{name}", f"must be > 0, got {getattr(self, name)}")
        _check(self.loop_overlap_area >= 0, f"{where}.loop_overlap_area", "must be >= 0")


@dataclass(frozen=True)
class ForecastConfig:
    """Observation: which objects are forecast and how often (A.5, A.6)."""

    map_radius: float = 50.0  # [m] objects and drivable polygons around the ego centre
    sample_every: int = 2  # [steps] one occupancy sample every 0.2 s
    max_vehicles: int = 50  # nearest objects kept per class
    max_pedestrians: int = 25
    max_bicycles: int = 10
    max_static: int = 50

    def validate(self, where: str) -> None:
        _check(self.map_radius > 0, f"{where}.map_radius", f"must be > 0, got {self.map_radius}")
        _check(self.sample_every >= 1, f"{where}.sample_every", f"must be >= 1, got {self.sample_every}")
        for name in ("max_vehicles", "max_pedestrians", "max_bicycles", "max_static"):
            _check(getattr(self, name) >= 0, f"{where}.{name}", f"must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class BrakeConfig:
    """Emergency brake (A.12)."""

    enabled: bool = True
    max_time_to_collision: float = 2.0  # [s] brake when the best proposal collides at fault this soon ...
    max_ego_speed: float = 5.0  # [m/s] ... and the ego is not faster than this
    moving_speed: float = 0.2  # [m/s] above: proportional braking, below: stopping controller
    moving_gain: float = 10.0  # [1/s] u = -gain * v when moving
    velocity_factor: float = 1.1  # correcting velocity = factor * (v + u) when moving
    stop_p_gain: float = 4.0  # [1/s] u = p (0 - v) + d (-a) when (nearly) stopped
    stop_d_gain: float = 1.0
    min_accel: float = -4.05  # [m/s^2] clip of u
    max_accel: float = 2.40  # [m/s^2]

    def validate(self, where: str) -> None:
        _check(self.max_time_to_collision >= 0 and self.max_ego_speed >= 0, where,
               "max_time_to_collision and max_ego_speed must be >= 0")
        _check(self.min_accel < self.max_accel, where, f"min_accel must be < max_accel, got {self}")


@dataclass(frozen=True)
class ComfortBounds:
    """Comfort thresholds (strict bounds), nuPlan's by default."""

    min_lon_accel: float = -4.05  # [m/s^2]
    max_lon_accel: float = 2.40  # [m/s^2]
    max_abs_lat_accel: float = 4.89  # [m/s^2]
    max_abs_jerk: float = 8.37  # [m/s^3]
    max_abs_lon_jerk: float = 4.13  # [m/s^3]
    max_abs_yaw_accel: float = 1.93  # [rad/s^2]
    max_abs_yaw_rate: float = 0.95  # [rad/s]

    def validate(self, where: str) -> None:
        _check(self.min_lon_accel < self.max_lon_accel, where, "min_lon_accel must be < max_lon_accel")
        for f in fields(self):
            if f.name.startswith("max_abs"):
                _check(getattr(self, f.name) > 0, f"{where}.{f.name}", "must be > 0")


@dataclass(frozen=True)
class PDMScorerConfig:
    """PDM-Closed's scorer (A.11): multiplicative x weighted average of progress, TTC, comfort."""

    kind: Literal["pdm"] = "pdm"
    progress_weight: float = 5.0
    ttc_weight: float = 5.0
    comfort_weight: float = 2.0
    progress_distance_threshold: float = 0.1  # [m] below this best progress every proposal gets 1
    clip_progress: bool = True  # raw progress clipped at >= 0
    direction_compliance: float = 2.0  # [m] oncoming progress below this: 1.0
    direction_violation: float = 6.0  # [m] below this: 0.5, else 0
    ttc_offsets: tuple[int, ...] = (0, 3, 6, 9)  # [steps] look-ahead of the projected ego box
    ttc_stopped_speed: float = 5e-3  # [m/s] steps at lower ego speed are skipped (None: never)
    ttc_min_speed: float = 0.0  # [m/s] the box is projected at max(speed, this)
    collision_stopped_speed: float = 0.05  # [m/s] ego / track counted as stopped at or below
    ahead_angle_deg: float = 30.0  # object ahead of the rear axle within this angle
    behind_angle_deg: float = 150.0  # object behind beyond this angle
    map_box_reduction: float = 0.0  # [m] ego length and width reduced by this for the map checks
    all_offroad_is_compliant: bool = False  # every proposal off-road: drivable area 1 for all
    comfort: ComfortBounds = field(default_factory=ComfortBounds)

    def validate(self, where: str) -> None:
        _validate_common(self, where)


@dataclass(frozen=True)
class SAHScorerConfig:
    """SAH-Drive's scorer (sah_drive_facts.md 1.4): weighted average only, x scale.

    Multiplicative metrics (collision, drivable area, driving direction, speed limit) only gate
    the progress term, which is normalised over the whole scored batch.
    """

    kind: Literal["sah"] = "sah"
    progress_weight: float = 4.0
    ttc_weight: float = 5.0
    comfort_weight: float = 1.0
    lane_following_weight: float = 1.0
    proximity_weight: float = 5.0
    scale: float = 100.0  # scores on a 0-100 scale
    progress_distance_threshold: float = 0.1  # [m]
    clip_progress: bool = False  # SAH keeps negative raw progress
    direction_compliance: float = 6.0  # [m]
    direction_violation: float = 12.0  # [m]
    ttc_offsets: tuple[int, ...] = (0, 3, 6, 9)  # [steps]
    ttc_stopped_speed: float | None = None  # SAH never skips stopped steps
    ttc_min_speed: float = 1.5  # [m/s] box projected at max(speed, 1.5 m/s)
    collision_stopped_speed: float = 0.05  # [m/s]
    ahead_angle_deg: float = 30.0
    behind_angle_deg: float = 150.0
    map_box_reduction: float = 0.3 * math.sqrt(2.0)  # [m] max_drivable_area_violation 0.3 x sqrt(2)
    all_offroad_is_compliant: bool = True
    max_overspeed: float = 2.23  # [m/s] speed-limit loss normaliser
    max_lane_deviation: float = 10.0  # [m] lane following: position score 0 beyond
    lane_following_every: int = 5  # [steps] every 5th state
    lane_following_max_vertices: int = 50  # centerlines longer than this are subsampled ...
    lane_following_stride: int = 5  # ... by this stride
    min_distance_to_lead: float = 1.0  # [m] proximity: distance / this, clipped to [0, 1]
    proximity_every: int = 10  # [steps] proximity checked at t = 0, 1, 2, 3, 4 s
    comfort: ComfortBounds = field(default_factory=lambda: ComfortBounds(
        min_lon_accel=-3.6, max_lon_accel=2.0, max_abs_lon_jerk=3.0))

    def validate(self, where: str) -> None:
        _validate_common(self, where)
        for name in ("lane_following_weight", "proximity_weight"):
            _check(getattr(self, name) >= 0, f"{where}.{name}", "must be >= 0")
        _check(self.scale > 0, f"{where}.scale", "must be > 0")
        for name in ("max_overspeed", "max_lane_deviation", "min_distance_to_lead"):
            _check(getattr(self, name) > 0, f"{where}.{name}", "must be > 0")
        for name in ("lane_following_every", "lane_following_max_vertices", "lane_following_stride",
                     "proximity_every"):
            _check(getattr(self, name) >= 1, f"{where}.{name}", "must be >= 1")


ScorerConfig = PDMScorerConfig | SAHScorerConfig


def _validate_common(cfg: PDMScorerConfig | SAHScorerConfig, where: str) -> None:
    weights = [v for k, v in vars(cfg).items() if k.endswith("_weight")]
    _check(all(w >= 0 for w in weights) and sum(weights) > 0, where, "weights must be >= 0 with a positive sum")
    _check(cfg.progress_distance_threshold >= 0, f"{where}.progress_distance_threshold", "must be >= 0")
    _check(0 <= cfg.direction_compliance <= cfg.direction_violation, where,
           "need 0 <= direction_compliance <= direction_violation")
    _check(len(cfg.ttc_offsets) >= 1 and all(o >= 0 for o in cfg.ttc_offsets), f"{where}.ttc_offsets",
           "need >= 1 non-negative step offset")
    _check(0 < cfg.ahead_angle_deg <= cfg.behind_angle_deg <= 180, where,
           "need 0 < ahead_angle_deg <= behind_angle_deg <= 180")
    _check(cfg.map_box_reduction >= 0, f"{where}.map_box_reduction", "must be >= 0")


@dataclass(frozen=True)
class PDMClosedConfig:
    """Everything :class:`~sah_cli.planners.pdm.planner.PDMClosedPlanner` needs."""

    name: str = "pdm_closed"
    idm: IDMPolicyConfig = field(default_factory=IDMPolicyConfig)
    proposals: ProposalConfig = field(default_factory=ProposalConfig)
    route: RouteConfig = field(default_factory=RouteConfig)
    forecast: ForecastConfig = field(default_factory=ForecastConfig)
    emergency_brake: BrakeConfig = field(default_factory=BrakeConfig)
    scorer: PDMScorerConfig | SAHScorerConfig = field(default_factory=PDMScorerConfig)

    def validate(self, where: str = "planner") -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if is_dataclass(value):
                value.validate(f"{where}.{f.name}")


#: The defaults as module-level values (frozen, so they can be shared as default arguments).
DEFAULT_ROUTE = RouteConfig()
DEFAULT_FORECAST = ForecastConfig()
DEFAULT_BRAKE = BrakeConfig()
DEFAULT_PDM_SCORER = PDMScorerConfig()
DEFAULT_SAH_SCORER = SAHScorerConfig()
DEFAULT_PLANNER = PDMClosedConfig()


# ------------------------------------------------------------------------------------------ parsing
def _coerce(value: Any, hint: Any, where: str) -> Any:
    """``value`` converted to the annotated type ``hint`` (SahError when it does not fit)."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return value
    if origin is Literal:
        _check(value in typing.get_args(hint), where, f"must be one of {typing.get_args(hint)}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(hint)
        if value is None:
            _check(type(None) in args, where, "must not be null")
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except SahError as err:
                errors.append(str(err))
        raise SahError(errors[0] if errors else f"{where}: invalid value {value!r}")
    if origin is tuple:
        _check(isinstance(value, list | tuple), where, f"must be a list, got {value!r}")
        (item, _ellipsis) = typing.get_args(hint)
        return tuple(_coerce(v, item, f"{where}[{i}]") for i, v in enumerate(value))
    if is_dataclass(hint):
        _check(isinstance(value, Mapping), where, f"must be a mapping, got {value!r}")
        return build_dataclass(hint, value, where)
    if hint is bool:
        _check(isinstance(value, bool), where, f"must be true or false, got {value!r}")
        return value
    if hint is int:
        _check(isinstance(value, int) and not isinstance(value, bool), where, f"must be an integer, got {value!r}")
        return int(value)
    if hint is float:
        _check(isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value), where,
               f"must be a finite number, got {value!r}")
        return float(value)
    if hint is str:
        _check(isinstance(value, str), where, f"must be a string, got {value!r}")
        return value
    raise SahError(f"{where}: unsupported type {hint}")  # pragma: no cover - a programming error


def build_dataclass(cls: type, data: Mapping, where: str):
    """An instance of the (nested, frozen) dataclass ``cls`` from a plain mapping: unknown keys and
    values of the wrong type raise SahError naming ``where.key``; missing keys keep the defaults."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    _check(not unknown, where, f"unknown key(s) {', '.join(map(str, unknown))}; valid keys: {', '.join(sorted(names))}")
    kwargs = {}
    for f in fields(cls):
        if f.name in data:
            kwargs[f.name] = _coerce(data[f.name], hints[f.name], f"{where}.{f.name}")
        elif f.default is MISSING and f.default_factory is MISSING:  # pragma: no cover - all fields have defaults
            raise SahError(f"{where}: missing key {f.name}")
    return cls(**kwargs)


def scorer_file(name: str) -> dict:
    """The dict of the packaged ``conf/scorer/<name>.yaml``."""
    from pathlib import Path

    from omegaconf import OmegaConf

    import sah_cli.conf

    folder = Path(sah_cli.conf.__file__).resolve().parent / "scorer"
    path = folder / f"{name}.yaml"
    if not path.exists():
        valid = ", ".join(sorted(p.stem for p in folder.glob("*.yaml")))
        raise SahError(f"unknown scorer '{name}'; valid: {valid}")
    return OmegaConf.to_container(OmegaConf.load(path), resolve=True)


def scorer_config_from_dict(data: Mapping | str | None, where: str = "scorer") -> PDMScorerConfig | SAHScorerConfig:
    """The scorer config of a ``conf/scorer/*.yaml`` dict (``kind: pdm`` or ``kind: sah``), or of
    the name of such a file."""
    if isinstance(data, str):
        data = scorer_file(data)
    _check(data is None or isinstance(data, Mapping), where, f"must be a scorer name or a mapping, got {data!r}")
    data = dict(data or {})
    kind = data.get("kind", "pdm")
    classes = {"pdm": PDMScorerConfig, "sah": SAHScorerConfig}
    _check(kind in classes, f"{where}.kind", f"must be one of {', '.join(classes)}, got {kind!r}")
    cfg = build_dataclass(classes[kind], data, where)
    cfg.validate(where)
    return cfg


def planner_config_from_dict(data: Mapping, where: str = "planner") -> PDMClosedConfig:
    """The planner config of the (composed) ``conf/planner/pdm_closed.yaml`` dict."""
    _check(isinstance(data, Mapping), where, f"must be a mapping, got {type(data).__name__}")
    data = dict(data)
    scorer = scorer_config_from_dict(data.pop("scorer", None), f"{where}.scorer")
    cfg = build_dataclass(PDMClosedConfig, data, where)
    cfg = PDMClosedConfig(**{f.name: getattr(cfg, f.name) for f in fields(cfg) if f.name != "scorer"}, scorer=scorer)
    cfg.validate(where)
    return cfg
