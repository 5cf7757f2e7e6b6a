"""``idm``: nuPlan's IDM planner - the intelligent driver model along the route centerline.

At the first call the planner fixes its path: the lane the ego is in, followed along the route's
roadblocks (it never changes lanes; where the route needs a lane change the path ends and the
planner stops there), then on along the straightest successors. At every call it finds the
nearest object whose box touches the path corridor (ego half width) ahead of the ego or the ego's
own footprint (then at distance 0, as nuPlan unites the corridor with the footprint: a car that
ran into the ego from behind makes it brake) - vehicles, pedestrians, bicycles, static objects
within 40 m, and red-light connectors on the path (as in nuPlan, a red
connector that the ego's footprint still overlaps is at distance 0: the ego stops where it is,
inside the junction if the light turned red behind it; yellow is ignored) - and integrates IDM
with forward Euler for 16 samples of 0.5 s (8 s). Objects are held at their current position
(nuPlan's static occupancy map); the lead's speed is its speed projected on the ego's heading
(negative for oncoming traffic, as in nuPlan).

Target speed: at the first call the IDM target is fixed to the starting lane's speed limit, at
least the ego's speed (nuPlan's ``IDMPlanner._initialize_ego_path``, devkit v1.0 and later: the
v1.2 behind every IDM figure the paper quotes; 10 m/s where a lane has no limit), and never lowered
for curves or slower lanes later on. ``use_speed_limit: false`` reproduces devkit v0.2, whose
``IDMPolicy.target_velocity`` setter only asserted and never stored the value, so its planner
always drove at ``target_velocity`` (10 m/s).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sah_cli.geometry import box_corners, project_points
from sah_cli.map.model import RoadMap
from sah_cli.scenario.paths import LanePath, build_path, follow_route
from sah_cli.sim.types import PACIFICA, PlannerInitialization, PlannerInput, Trajectory
from sah_cli.types import LightState, StateIdx, TurnKind


@dataclass(frozen=True)
class IDMPlannerConfig:
    """nuPlan's ``idm_planner.yaml`` constants."""

    target_velocity: float = 10.0  # [m/s] the IDM target where the starting lane has no speed limit
    use_speed_limit: bool = True  # false: always target_velocity (devkit v0.2, see the module doc)
    min_gap_to_lead_agent: float = 1.0  # [m]
    headway_time: float = 1.5  # [s]
    accel_max: float = 1.0  # [m/s^2]
    decel_max: float = 3.0  # [m/s^2]
    exponent: float = 4.0
    samples: int = 16
    sample_interval: float = 0.5  # [s]
    occupancy_map_radius: float = 40.0  # [m] objects farther from the ego's centre are not seen
    path_extension: float = 150.0  # [m] straight-ahead continuation after the route

    def __post_init__(self) -> None:
        for name in ("target_velocity", "headway_time", "accel_max", "decel_max", "sample_interval",
                     "occupancy_map_radius"):
            if not getattr(self, name) > 0:
                raise ValueError(f"idm planner: {name} must be positive, got {getattr(self, name)}")
        if self.min_gap_to_lead_agent < 0 or self.samples < 1:
            raise ValueError("idm planner: min_gap_to_lead_agent must be >= 0 and samples >= 1")


def idm_step(v: float, v0: float, gap: float, v_lead: float, cfg: IDMPlannerConfig) -> float:
    """IDM acceleration [m/s^2] as nuPlan's ``IDMPolicy.idm_model`` computes it, clipped to
    ``[-decel_max, accel_max]``: the desired gap s* is not clamped at zero (a much faster lead can
    make it negative, which still brakes since s* enters squared) and the gap is floored at
    ``min_gap_to_lead_agent``."""
    v0 = max(v0, 0.1)
    s_star = (cfg.min_gap_to_lead_agent + v * cfg.headway_time
              + v * (v - v_lead) / (2.0 * np.sqrt(cfg.accel_max * cfg.decel_max)))
    gap = max(gap, cfg.min_gap_to_lead_agent)
    a = cfg.accel_max * (1.0 - (max(v, 0.0) / v0) ** cfg.exponent - (s_star / gap) ** 2)
    return float(np.clip(a, -cfg.decel_max, cfg.accel_max))


def _straightest(road_map: RoadMap, lane_id: int, exclude: set[int]) -> int | None:
    succ = [s for s in road_map.lanes[lane_id].successors if s not in exclude]
    if not succ:
        return None
    rank = {TurnKind.STRAIGHT: 0, TurnKind.NONE: 0, TurnKind.RIGHT: 1, TurnKind.LEFT: 1, TurnKind.UTURN: 2}
    return min(succ, key=lambda s: (rank.get(road_map.lanes[s].turn, 3), s))


def route_path(road_map: RoadMap, ego_state: np.ndarray, route: tuple[int, ...], extension: float) -> LanePath:
    """The lane path the ego follows: its lane along the route, then the straightest successors."""
    xy, yaw = ego_state[:2], float(ego_state[StateIdx.YAW])
    route_lanes = {lid for rb in route if rb in road_map.roadblocks for lid in road_map.roadblocks[rb].lanes}
    start = road_map.lane_at(xy, yaw, among=route_lanes)  # the ego's lane on the route, if it is on it
    if start is None:
        start = road_map.lane_at(xy, yaw, max_dist=10.0)
    if start is None:
        raise ValueError("idm planner: the ego is not near any lane")
    if road_map.lanes[start].roadblock in route:
        lanes, kind = follow_route(road_map, start, list(route), 0.0)
    else:
        lanes, kind = [start], "exit"
    if kind == "exit":
        extra, seen = 0.0, set(lanes)
        while extra < extension:
            nxt = _straightest(road_map, lanes[-1], seen)
            if nxt is None:
                break
            lanes.append(nxt)
            seen.add(nxt)
            extra += road_map.lanes[nxt].length
    return build_path(road_map, lanes, kind)


class IDMPlanner:
    """nuPlan's IDM planner (see the module docstring)."""

    name = "idm"

    def __init__(self, config: IDMPlannerConfig | None = None) -> None:
        self.cfg = config or IDMPlannerConfig()
        self.path: LanePath | None = None
        self.route: tuple[int, ...] = ()
        self.target: float = self.cfg.target_velocity

    def initialize(self, init: PlannerInitialization) -> None:
        self.path = None
        self.route = init.route
        self.map = init.map

    def _obstacles(self, inp: PlannerInput, s_ego: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Arc lengths of the rear ``[M]`` and front ``[M]`` edges and speeds along the path ``[M]``
        of everything touching the corridor ahead of the ego."""
        path = self.path
        half = PACIFICA.half_width
        front, rear = PACIFICA.front_length, PACIFICA.rear_length
        yaw0 = float(inp.ego_state[StateIdx.YAW])
        out_s, out_e, out_v = [], [], []
        ag = inp.agents
        if len(ag):
            st = ag.states
            # Shape: (N, 4, 2) object corners, projected on the path.
            corners = box_corners(st[:, 0], st[:, 1], st[:, 2], ag.size[:, 0], ag.size[:, 1])
            cx = inp.ego_state[0] + PACIFICA.rear_axle_to_center * np.cos(yaw0)
            cy = inp.ego_state[1] + PACIFICA.rear_axle_to_center * np.sin(yaw0)
            near = np.hypot(st[:, 0] - cx, st[:, 1] - cy) < self.cfg.occupancy_map_radius
            if near.any():
                c = corners[near].reshape(-1, 2)
                s_c, lat_c = project_points(path.xy, path.s, c)
                s_c, lat_c = s_c.reshape(-1, 4), lat_c.reshape(-1, 4)
                # a box touches the corridor when its corners straddle it or one lies inside it
                inside = (np.abs(lat_c) < half).any(1) | ((lat_c.max(1) > -half) & (lat_c.min(1) < half)
                                                          & (np.sign(lat_c.max(1)) != np.sign(lat_c.min(1))))
                on_path = (s_c.max(1) > 0.0) & (s_c.min(1) < path.length - 1e-3)
                keep = inside & on_path
                idx = np.flatnonzero(near)[keep]
                # nuPlan: the object's speed projected on the ego's heading, not clamped
                v_along = st[idx, 3] * np.cos(yaw0) + st[idx, 4] * np.sin(yaw0)
                s_min, s_max = s_c[keep].min(1), s_c[keep].max(1)
                # nuPlan's corridor is united with the ego's footprint: an object touching the
                # footprint (a car that ran into the ego from behind, one cutting in alongside)
                # is the lead at distance 0
                touching = (s_min < s_ego + front) & (s_max > s_ego - rear)
                out_s += list(np.where(touching, s_ego + front, s_min))
                out_e += list(np.where(touching, np.maximum(s_max, s_ego + front + 0.01), s_max))
                out_v += list(v_along)
        # red lights: nuPlan puts every red connector of the route into the occupancy map as an
        # obstacle; one that the ego's footprint still overlaps is at distance 0, so the ego stops
        # where it is (inside the junction when the light turned red behind it)
        for lid in path.lanes:
            lane = self.map.lanes[lid]
            start = path.lane_start[lid]
            end = start + lane.length
            if end < s_ego - rear or not lane.is_connector or lane.light_group is None:
                continue
            if inp.light_states.get(lane.light_group) == LightState.RED:
                inside = start <= s_ego + front
                out_s.append(s_ego + front if inside else start)
                out_e.append(max(end, s_ego + front + 1.0))
                out_v.append(0.0)
        if path.end_kind == "blocked":
            out_s.append(path.length)
            out_e.append(path.length + 1e3)
            out_v.append(0.0)
        return (np.asarray(out_s, dtype=np.float64), np.asarray(out_e, dtype=np.float64),
                np.asarray(out_v, dtype=np.float64))

    def _initial_target(self, v_ego: float) -> float:
        """The IDM target speed [m/s] (see the module docstring)."""
        cfg = self.cfg
        if not cfg.use_speed_limit:
            return cfg.target_velocity  # devkit v0.2
        lane_limit = self.map.lanes[self.path.lanes[0]].speed_limit
        limit = float(lane_limit) if np.isfinite(lane_limit) and lane_limit > 0 else cfg.target_velocity
        return max(limit, v_ego)  # devkit v1.x

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        cfg = self.cfg
        ego = inp.ego_state
        v = float(max(ego[StateIdx.VX], 0.0))
        if self.path is None:
            self.path = route_path(inp.map, ego, self.route, cfg.path_extension)
            self.target = self._initial_target(v)
        path = self.path
        s = float(project_points(path.xy, path.s, ego[None, :2])[0][0])
        obs_s, obs_e, obs_v = self._obstacles(inp, s)
        front = PACIFICA.front_length
        out = [(s, v)]
        for _ in range(cfg.samples):
            # objects whose far edge the front bumper has not passed (an overlapped one stays the lead)
            ahead = obs_e > s + front
            if ahead.any():
                j = int(np.argmin(np.where(ahead, obs_s, np.inf)))
                gap, v_lead = float(obs_s[j] - (s + front)), float(obs_v[j])
            else:
                gap, v_lead = path.length - (s + front) + 1e3, 0.0
            a = idm_step(v, self.target, gap, v_lead, cfg)
            dt = cfg.sample_interval
            s = min(s + max(v * dt, 0.0), path.length)
            v = max(v + a * dt, 0.0)
            out.append((s, v))
        s_arr = np.array([p[0] for p in out])
        xy = path.point(s_arr)
        yaw = path.heading_at(s_arr)
        states = np.zeros((len(out), 11))
        states[:, StateIdx.X], states[:, StateIdx.Y], states[:, StateIdx.YAW] = xy[:, 0], xy[:, 1], yaw
        states[:, StateIdx.VX] = [p[1] for p in out]
        return Trajectory(states=states, dt=cfg.sample_interval)
