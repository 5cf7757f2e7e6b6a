"""PDM stage 2: the observation, a constant-velocity forecast of the objects around the ego.

Re-implements PDM's ``PDMObservation`` (pdm_nuplan_facts.md A.5) as arrays: the objects within
``map_radius`` of the ego centre (nearest first, capped per class), each box translated rigidly at
its current speed along its heading (or against it when the velocity points backwards); static
objects stay put. The forecast is sampled every ``sample_every`` steps (0.2 s), so step ``k`` reads
sample ``k // sample_every``. The lane connectors of the route under a red light are obstacles for
the IDM lead search only (the scorer ignores them).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon

from sah_cli.geometry import box_corners
from sah_cli.map.model import RoadMap
from sah_cli.planners.pdm.collision import obb_overlap
from sah_cli.planners.pdm.config import DEFAULT_FORECAST, ForecastConfig
from sah_cli.sim.types import PACIFICA, AgentFrame, VehicleParameters
from sah_cli.types import DYNAMIC_TYPES, AgentIdx, AgentType, LightState

A = AgentIdx


@dataclass(frozen=True, eq=False)
class Forecast:
    """Forecast boxes of ``M`` objects at ``J`` samples.

    Attributes:
        ids, types: ``[M]`` track ids and :class:`AgentType`.
        is_agent: ``[M]`` vehicle, pedestrian or bicycle (the others are static objects).
        half_length, half_width, yaw: ``[M]`` box half extents [m] and heading [rad].
        cos, sin: ``[M]`` of ``yaw``.
        speed: ``[M]`` current speed ``|v|`` [m/s] (0 for static objects).
        centres: ``[J, M, 2]`` box centres at ``t_j = j * sample_every * dt``.
        sample_every: steps per sample; dt: step [s].
        red_light_ids: lane connectors under a red light (on the route).
        red_light_polygons: their polygons.
    """

    ids: np.ndarray
    types: np.ndarray
    is_agent: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray
    yaw: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    speed: np.ndarray
    centres: np.ndarray
    sample_every: int
    dt: float
    red_light_ids: tuple[int, ...] = ()
    red_light_polygons: tuple[Polygon, ...] = ()

    @property
    def num_objects(self) -> int:
        return len(self.ids)

    @property
    def num_samples(self) -> int:
        return self.centres.shape[0]

    def sample_index(self, steps: np.ndarray) -> np.ndarray:
        """Sample read at each step (``step // sample_every``, clipped to the last sample)."""
        return np.minimum(np.asarray(steps) // self.sample_every, self.num_samples - 1)

    def corners(self, sample: np.ndarray | int) -> np.ndarray:
        """``[..., M, 4, 2]`` box corners (front-left, front-right, rear-right, rear-left) at samples."""
        c = self.centres[sample]
        return box_corners(c[..., 0], c[..., 1], self.yaw, 2 * self.half_length, 2 * self.half_width)


def _nearest_per_class(types: np.ndarray, dist: np.ndarray, cfg: ForecastConfig) -> np.ndarray:
    """Indices kept: the nearest objects of each class up to its cap, ordered by distance."""
    groups = (
        (types == AgentType.VEHICLE, cfg.max_vehicles),
        (types == AgentType.PEDESTRIAN, cfg.max_pedestrians),
        (types == AgentType.BICYCLE, cfg.max_bicycles),
        (~np.isin(types, [int(t) for t in DYNAMIC_TYPES]), cfg.max_static),
    )
    keep = []
    for mask, cap in groups:
        idx = np.flatnonzero(mask)
        keep.append(idx[np.argsort(dist[idx], kind="stable")[:cap]])
    keep = np.concatenate(keep)
    return keep[np.argsort(dist[keep], kind="stable")]


def ego_center(ego_state: np.ndarray, params: VehicleParameters = PACIFICA) -> np.ndarray:
    """``[2]`` box centre of a rear-axle state."""
    d = params.rear_axle_to_center
    return np.array([ego_state[0] + d * np.cos(ego_state[2]), ego_state[1] + d * np.sin(ego_state[2])])


def red_light_connectors(road_map: RoadMap, light_states: Mapping[int, int], lanes_on_route: frozenset[int]
                         ) -> list[int]:
    """Route lane connectors whose light group is red (sorted)."""
    out = set()
    for group, state in light_states.items():
        if int(state) == LightState.RED:
            out.update(c for c in road_map.group_connectors.get(int(group), ()) if c in lanes_on_route)
    return sorted(out)


def build_forecast(agents: AgentFrame, ego_state: np.ndarray, road_map: RoadMap, light_states: Mapping[int, int],
                   lanes_on_route: frozenset[int], num_steps: int, dt: float, cfg: ForecastConfig = DEFAULT_FORECAST,
                   ignored_objects: Iterable[int] = (), ignored_lights: Iterable[int] = (),
                   params: VehicleParameters = PACIFICA) -> Forecast:
    """The forecast over ``num_steps`` steps (samples 0 .. num_steps // sample_every).

    Args:
        agents: the objects observed now (box centre, global velocity).
        ego_state: ``[S]`` current ego state (rear axle).
        light_states: ``{light group: LightState}`` now.
        lanes_on_route: ids of the route lanes (only their red connectors become obstacles).
        ignored_objects, ignored_lights: ids to leave out (PDM's "collided" memory).
    """
    centre = ego_center(ego_state, params)
    st = agents.states
    dist = np.hypot(st[:, A.X] - centre[0], st[:, A.Y] - centre[1])
    ok = (dist <= cfg.map_radius) & ~np.isin(agents.ids, np.fromiter(ignored_objects, np.int64))
    sel = np.flatnonzero(ok)
    sel = sel[_nearest_per_class(agents.types[sel], dist[sel], cfg)]
    types = agents.types[sel]
    is_agent = np.isin(types, [int(t) for t in DYNAMIC_TYPES])
    yaw = st[sel, A.YAW]
    c, s = np.cos(yaw), np.sin(yaw)
    vx, vy = st[sel, A.VX], st[sel, A.VY]
    speed = np.where(is_agent, np.hypot(vx, vy), 0.0)
    # forecast direction: the heading, or its opposite when the velocity points backwards
    sign = np.where(vx * c + vy * s >= 0.0, 1.0, -1.0)
    n_samples = num_steps // cfg.sample_every + 1
    t = np.arange(n_samples) * cfg.sample_every * dt
    # Shape: (J, M, 2) centres at the sample times.
    disp = (speed * sign)[None, :] * t[:, None]
    centres = np.stack([st[sel, A.X][None] + disp * c[None], st[sel, A.Y][None] + disp * s[None]], axis=-1)
    skip = set(int(i) for i in ignored_lights)
    reds = [cid for cid in red_light_connectors(road_map, light_states, lanes_on_route) if cid not in skip]
    return Forecast(
        ids=agents.ids[sel].copy(), types=types.copy(), is_agent=is_agent,
        half_length=agents.size[sel, 0] / 2.0, half_width=agents.size[sel, 1] / 2.0,
        yaw=yaw, cos=c, sin=s, speed=speed, centres=centres, sample_every=cfg.sample_every, dt=dt,
        red_light_ids=tuple(reds), red_light_polygons=tuple(road_map.lanes[cid].polygon for cid in reds),
    )


def touching_objects(agents: AgentFrame, ego_state: np.ndarray, params: VehicleParameters = PACIFICA) -> np.ndarray:
    """Ids of the objects whose current box overlaps the ego footprint (PDM's collided memory)."""
    if len(agents) == 0:
        return np.zeros(0, dtype=np.int64)
    centre = ego_center(ego_state, params)
    st = agents.states
    ce, se = np.cos(ego_state[2]), np.sin(ego_state[2])
    hit = obb_overlap(st[:, A.X] - centre[0], st[:, A.Y] - centre[1], ce, se, params.length / 2, params.width / 2,
                      np.cos(st[:, A.YAW]), np.sin(st[:, A.YAW]), agents.size[:, 0] / 2, agents.size[:, 1] / 2)
    return agents.ids[hit]


def lights_enclosing_ego(road_map: RoadMap, connectors: Iterable[int], ego_state: np.ndarray,
                         params: VehicleParameters = PACIFICA) -> list[int]:
    """Red connectors whose polygon contains the whole ego footprint (they join the collided memory)."""
    connectors = list(connectors)
    if not connectors:
        return []
    centre = ego_center(ego_state, params)
    corners = box_corners(centre[0], centre[1], ego_state[2], params.length, params.width)
    footprint = Polygon(corners)
    return [cid for cid in connectors if road_map.lanes[cid].polygon.contains(footprint)]
