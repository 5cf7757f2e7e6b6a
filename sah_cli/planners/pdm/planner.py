"""PDM-Closed (Dauner et al., 2023), the rule-based planner, as one numbered recipe per call.

Per call (pdm_nuplan_facts.md A.1):

0. First call only: route correction, starting lane, centerline by Dijkstra, the proposal paths
   (centerline and its offsets). They stay fixed for the scenario, as in PDM-Closed.
1. Observation: the collided memory, the constant-velocity forecast, red-light connectors.
2. The drivable polygons near the ego; the starting lane and its speed limit.
3. Proposals: the IDM policies unrolled along every path (to the output horizon at once).
4. Simulation of the first ``proposal_steps`` steps with the LQR tracker + kinematic bicycle.
5. Scoring.
6. Emergency brake, or the best proposal's IDM poses up to the output horizon.

:meth:`PDMClosedPlanner.propose` runs steps 1-5 and returns every intermediate result, so the
hybrid planner can reuse the context to score more proposals with the same scorer.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from sah_cli.map.model import RoadMap
from sah_cli.planners.pdm.centerline import build_centerline, correct_route, route_lanes, starting_lane
from sah_cli.planners.pdm.config import (DEFAULT_PLANNER, PDMClosedConfig, PDMScorerConfig, SAHScorerConfig,
                                         planner_config_from_dict, scorer_config_from_dict)
from sah_cli.planners.pdm.drivable import chunk_index, local_drivable_area
from sah_cli.planners.pdm.emergency import brake_trajectory, needs_emergency_brake
from sah_cli.planners.pdm.forecast import (Forecast, build_forecast, ego_center, lights_enclosing_ego,
                                           red_light_connectors, touching_objects)
from sah_cli.planners.pdm.path import Path
from sah_cli.planners.pdm.proposals import (IDMRollout, lead_candidates, proposal_grid, proposal_paths, target_speeds,
                                            unroll_idm)
from sah_cli.planners.pdm.sah_scorer import SAHScorer
from sah_cli.planners.pdm.scorer import PDMScorer, ScoreResult, ScoringContext
from sah_cli.sim.lqr import simulate_proposals_with_commands
from sah_cli.sim.types import PACIFICA, PlannerInitialization, PlannerInput, Trajectory, VehicleParameters
from sah_cli.types import EGO_STATE_DIM, SahError, StateIdx

S = StateIdx
PROGRESS_BEHIND = 30.0  # [m] the progress projection searches the centerline this far behind the ego ...
PROGRESS_AHEAD = 200.0  # [m] ... and this far ahead
START_BEHIND, START_AHEAD = 30.0, 100.0  # [m] window of the per-call projection of the ego on the paths


@dataclass(frozen=True, eq=False)
class RuleStep:
    """Everything one PDM-Closed call computed (steps 1-5).

    Attributes:
        context: the scoring context (forecast, drivable polygons, centerline, ...).
        rollout: the IDM unroll of every proposal to the output horizon.
        proposals: ``[P, proposal_steps + 1, 3]`` reference poses that were simulated.
        states: ``[P, proposal_steps + 1, S]`` simulated states.
        scores: the scorer's result.
        speed_limit: the starting lane's speed limit [m/s].
        commands: ``[P, proposal_steps, 2]`` the tracker's (acceleration, steering rate) commands.
    """

    context: ScoringContext
    rollout: IDMRollout
    proposals: np.ndarray
    states: np.ndarray
    scores: ScoreResult
    speed_limit: float
    commands: np.ndarray | None = None

    @property
    def best(self) -> int:
        return self.scores.best


def build_scorer(cfg: PDMScorerConfig | SAHScorerConfig | Mapping) -> PDMScorer | SAHScorer:
    """The scorer of a scorer config (a dataclass, or the dict of ``conf/scorer/*.yaml``)."""
    if isinstance(cfg, Mapping):
        cfg = scorer_config_from_dict(_plain(cfg))
    return SAHScorer(cfg) if isinstance(cfg, SAHScorerConfig) else PDMScorer(cfg)


class PDMClosedPlanner:
    """PDM-Closed implementing the :class:`~sah_cli.sim.types.Planner` protocol (module docstring)."""

    def __init__(self, cfg: PDMClosedConfig = DEFAULT_PLANNER, params: VehicleParameters = PACIFICA) -> None:
        self.cfg = cfg
        self.name = cfg.name
        self.params = params
        self.scorer = build_scorer(cfg.scorer)
        self._map: RoadMap | None = None
        self._route: tuple[int, ...] = ()
        self._reset()

    def _reset(self) -> None:
        self._lanes_on_route: frozenset[int] = frozenset()
        self._paths: list[Path] | None = None
        self._offsets = np.array([0.0, *self.cfg.proposals.lateral_offsets])
        self._s0: float | None = None
        self._collided: set[int] = set()
        self._collided_lights: set[int] = set()
        self._red_cache: dict = {}
        self.centerline_lanes: tuple[int, ...] = ()

    # ------------------------------------------------------------------------------------ protocol
    def initialize(self, init: PlannerInitialization) -> None:
        self._map = init.map
        self._route = tuple(init.route)
        self._dt = float(init.dt)
        if abs(self._dt - self.cfg.proposals.dt) > 1e-9:
            raise SahError(f"pdm_closed: the simulation step {self._dt} s differs from proposals.dt "
                           f"{self.cfg.proposals.dt} s")
        self._reset()
        chunk_index(init.map)  # build the map's polygon chunks now, not in the first call

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        """The PDM-Closed trajectory: ``output_steps + 1`` rear-axle poses every ``dt`` from now."""
        cfg = self.cfg
        n_out = cfg.proposals.output_steps
        ego = np.asarray(inp.ego_state, dtype=np.float64)
        step = self.propose(inp)
        if step is None:  # no lane to follow: stop where we are
            states = brake_trajectory(ego, n_out, cfg.proposals.dt, cfg.emergency_brake, self.params)
            return Trajectory(states, cfg.proposals.dt, mode="rule", info={"emergency_brake": True, "no_route": True})
        best = step.best
        time_to_collision = float(step.scores.collision_step[best]) * cfg.proposals.dt
        brake = needs_emergency_brake(time_to_collision, float(np.hypot(ego[S.VX], ego[S.VY])), cfg.emergency_brake)
        if brake:
            states = brake_trajectory(ego, n_out, cfg.proposals.dt, cfg.emergency_brake, self.params)
        else:
            states = np.zeros((n_out + 1, EGO_STATE_DIM))
            states[:, :3] = step.rollout.poses[best, : n_out + 1]
        info = {"best": best, "best_score": float(step.scores.scores[best]), "emergency_brake": brake,
                "speed_limit": step.speed_limit}
        return Trajectory(states, cfg.proposals.dt, mode="rule", proposals=step.proposals[:, :, :3], info=info)

    # ------------------------------------------------------------------------------------ recipe
    def _setup(self, ego: np.ndarray) -> bool:
        """Step 0: route, centerline and proposal paths (first call only). False when there is no lane."""
        road_map = self._map
        route = correct_route(road_map, self._route, ego, self.cfg.route)
        self._route = route
        self._lanes_on_route = route_lanes(road_map, route)
        lane = starting_lane(road_map, self._lanes_on_route, ego, params=self.params)
        if lane is None:
            lane = road_map.lane_at(ego[:2], float(ego[S.YAW]), max_dist=20.0)
            if lane is None:
                return False
        centerline, self.centerline_lanes, _ = build_centerline(road_map, route, lane, self.cfg.route.search_depth)
        self._paths = proposal_paths(centerline, self.cfg.proposals.lateral_offsets)
        return True

    def _ego_progress(self, ego: np.ndarray) -> np.ndarray:
        """``[L]`` rear-axle progress on every path (windowed around the last one after the first call).

        The rear axle is projected on the centerline; its nearest segment and fraction give the
        progress on the offset paths (their vertices correspond to the centerline's).
        """
        window = (-np.inf, np.inf) if self._s0 is None else (self._s0 - START_BEHIND, self._s0 + START_AHEAD)
        _, _, seg, frac = self._paths[0].frenet(ego[None, :2], *window)
        self._s0 = float(self._paths[0].s_at(seg, frac)[0])
        return np.array([float(path.s_at(seg, frac)[0]) for path in self._paths])

    def _observe(self, inp: PlannerInput, ego: np.ndarray) -> Forecast:
        """Step 1: collided memory and forecast."""
        cfg, road_map = self.cfg, self._map
        self._collided.update(int(i) for i in touching_objects(inp.agents, ego, self.params))
        reds = red_light_connectors(road_map, inp.light_states, self._lanes_on_route)
        self._collided_lights.update(lights_enclosing_ego(road_map, reds, ego, self.params))
        horizon = max(cfg.proposals.output_steps, cfg.proposals.proposal_steps + max(self.scorer.cfg.ttc_offsets))
        return build_forecast(inp.agents, ego, road_map, inp.light_states, self._lanes_on_route, horizon,
                              cfg.proposals.dt, cfg.forecast, self._collided, self._collided_lights, self.params)

    def propose(self, inp: PlannerInput) -> RuleStep | None:
        """Steps 0-5 of the recipe (None when the ego has no lane to follow)."""
        if self._map is None:
            raise SahError("pdm_closed: compute_trajectory called before initialize")
        cfg, road_map, params = self.cfg, self._map, self.params
        ego = np.asarray(inp.ego_state, dtype=np.float64)
        dt = cfg.proposals.dt
        # 0. route, centerline, paths
        if self._paths is None and not self._setup(ego):
            return None
        # 1. observation
        forecast = self._observe(inp, ego)
        # 2. drivable polygons, starting lane, speed limit
        drivable = local_drivable_area(road_map, ego_center(ego, params), cfg.forecast.map_radius,
                                       self._lanes_on_route)
        lane = starting_lane(road_map, self._lanes_on_route, ego, drivable.lane_ids, params)
        speed_limit = float(road_map.lanes[lane].speed_limit) if lane is not None else float("nan")
        # 3. proposals
        policies = target_speeds(speed_limit, cfg.idm)
        path_of, targets = proposal_grid(len(self._paths), policies)
        s0 = self._ego_progress(ego)
        corridor = float(policies.max()) * cfg.proposals.output_steps * dt
        cands = lead_candidates(self._paths, self._offsets, s0, corridor, forecast,
                                cfg.proposals.output_steps // cfg.forecast.sample_every + 1, params.half_width,
                                self._red_cache)
        rollout = unroll_idm(self._paths, path_of, s0, float(ego[S.VX]), targets, cands,
                             cfg.proposals.output_steps, dt, cfg.forecast.sample_every, cfg.idm, params)
        proposals = rollout.poses[:, : cfg.proposals.proposal_steps + 1]
        # 4. simulation
        states, commands = simulate_proposals_with_commands(ego, proposals, dt)
        # 5. scoring
        ctx = ScoringContext(
            ego_state=ego, forecast=forecast, drivable=drivable, centerline=self._paths[0],
            lanes_on_route=self._lanes_on_route, road_map=road_map, speed_limit=speed_limit,
            lead_object=rollout.lead_object, progress_window=(s0[0] - PROGRESS_BEHIND, s0[0] + PROGRESS_AHEAD),
            dt=dt, vehicle=params)
        scores = self.scorer.score(states, ctx)
        return RuleStep(ctx, rollout, proposals, states, scores, speed_limit, commands)


def _plain(cfg) -> dict:
    """A plain dict of a mapping (an OmegaConf ``DictConfig`` is resolved first)."""
    if isinstance(cfg, dict):
        return cfg
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf comes with hydra
        pass
    return dict(cfg)


def build_pdm_planner(cfg: Mapping) -> PDMClosedPlanner:
    """PDM-Closed from the dict of ``conf/planner/pdm_closed.yaml`` (scorer included).

    Raises:
        SahError: unknown keys, wrong types or invalid values (the message names the key).
    """
    return PDMClosedPlanner(planner_config_from_dict(_plain(cfg)))
