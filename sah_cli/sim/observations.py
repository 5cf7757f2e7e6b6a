"""Closed-loop observations: what the other road users do while the ego is simulated.

Three worlds, picked by name through :func:`build_observation`:

``nonreactive``
    Log replay: at iteration ``k`` the valid objects of the log at index ``HISTORY_STEPS + k``.
``reactive``
    nuPlan's IDM agents (pdm_nuplan_facts.md B.5): every vehicle present at t = 0 becomes an agent
    that follows lane centerlines with IDM and reacts to the ego, to the other agents, to the
    log-replayed objects and to red lights. Pedestrians, bicycles and static objects are replayed
    from the log (open loop); scripted pedestrians start when the ego comes close.
``interplan``
    interPlan's IDM modified agents (interplan_facts.md §3.1): the same agents, plus the per-agent
    behaviours (ASSERTIVE / CAUTIOUS / MIXED / DEFAULT) towards the ego's 3 s constant-velocity
    footprint ("ego_expanded").

Parked obstacle vehicles (``Behavior.STOPPED``) never move in either IDM world.

The IDM step is vectorised over agents: every agent has a path polyline resampled at 1 m (padded
``[N, P]`` arrays), a progress ``s`` and a speed ``v``. The lead search linearises every candidate
object's points onto a look-ahead window of each agent path in one batched computation; a
per-agent oriented-box prefilter keeps the candidate pairs few.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import shapely

from sah_cli.geometry import Array, box_corners, project_points, wrap_angle
from sah_cli.scenario.paths import LanePath, build_path, follow_route
from sah_cli.scenario.scenario import HISTORY_STEPS, Scenario
from sah_cli.sim.agent_paths import AgentPaths
from sah_cli.sim.idm import (
    EgoGeometry,
    IDMConfig,
    box_outline,
    candidate_pairs,
    idm_acceleration,
    lead_search,
    oriented_boxes,
    overlap_one_many,
)
from sah_cli.sim.types import PACIFICA, AgentFrame
from sah_cli.types import AgentType, Behavior, LaneType, LightState, StateIdx


# Bumped whenever a world's behaviour changes, so that stored result rows simulated with the old
# agents are not reused on resume (it is part of sah simulate's row key).
AGENTS_VERSION = "agents-2"  # issue 16: nuPlan's longitudinal model, interPlan's letters and pedestrians


class Observation(Protocol):
    """The world around the ego during a closed-loop run.

    ``initialize`` once per scenario; then, per iteration ``k``, ``observe`` returns every object
    at ``k`` and ``advance`` moves the world to ``k + 1`` given the ego state ``[S]`` (rear axle)
    and the light states ``{group: LightState}`` at ``k``.
    """

    name: str

    def initialize(self, scenario: Scenario) -> None: ...

    def observe(self) -> AgentFrame: ...

    def advance(self, ego_state: np.ndarray, light_states: dict[int, int]) -> None: ...


# ---------------------------------------------------------------------------- log replay
def scripted_pedestrians(agents) -> np.ndarray:
    """``[N]`` bool: interPlan's scripted pedestrians (they start when the ego comes close). interPlan
    reports their velocity as 0 (interplan_facts.md §1.5), so every world here does too."""
    return (agents.types == AgentType.PEDESTRIAN) & np.isfinite(agents.trigger_distance)


def standing(states: Array, mask: np.ndarray) -> Array:
    """``states`` ``[..., 5]`` with the velocity of the rows in ``mask`` set to 0 (a copy)."""
    if not mask.any():
        return states
    out = np.array(states, copy=True)
    out[mask, ..., 3:5] = 0.0
    return out


class LogReplayObservation:
    """``nonreactive``: the log's valid objects at every iteration (scripted pedestrians where the
    log has them, reported standing as interPlan reports them)."""

    name = "nonreactive"

    def __init__(self, **_ignored: object) -> None:
        # the IDM worlds' parameters are accepted (and unused) so that one config can switch worlds
        self._scenario: Scenario | None = None
        self._iteration = 0

    def initialize(self, scenario: Scenario) -> None:
        self._scenario = scenario
        self._iteration = 0
        self._states = standing(scenario.agents.states, scripted_pedestrians(scenario.agents))

    def observe(self) -> AgentFrame:
        sc = self._scenario
        t = min(HISTORY_STEPS + self._iteration, sc.num_steps - 1)
        ag = sc.agents
        m = ag.valid[:, t]
        return AgentFrame(ag.ids[m], ag.types[m], ag.size[m], self._states[m, t])

    def advance(self, ego_state: np.ndarray, light_states: dict[int, int]) -> None:
        self._iteration += 1


# ---------------------------------------------------------------------------- open-loop objects
class _OpenLoop:
    """Log-replayed objects plus scripted pedestrians that start when the ego comes close.

    A scripted pedestrian (finite ``trigger_distance``) waits at the start of its ``ped_path``
    until the ego's distance to it along the ego's route path (the expert driver's measure: the
    projection of the start point minus that of the rear axle) is below the trigger distance at
    iteration ``k``; from ``k + 1`` on it walks the straight path in ``cross_time`` seconds and then
    stays at its end. Pedestrians the log shows walking at t = 0 keep the logged start time.
    Scripted pedestrians report a velocity of 0, walking or not (interPlan's), also where they are
    replayed from the log.
    """

    def __init__(self, scenario: Scenario, rows: np.ndarray, scripted: np.ndarray, show_waiting: bool) -> None:
        ag = scenario.agents
        self.map = scenario.map
        self.route = list(scenario.route)
        self.dt = scenario.dt
        self.num_steps = scenario.num_steps
        self.show_waiting = show_waiting
        # replayed tracks
        self.rows = rows
        self.ids, self.types, self.size = ag.ids[rows], ag.types[rows], ag.size[rows]
        self.states, self.valid = standing(ag.states[rows], scripted_pedestrians(ag)[rows]), ag.valid[rows]
        # Shape: (R, T, 6, 2) outline points of every replayed object at every log step.
        st = self.states
        self.outline = box_outline(box_corners(st[..., 0], st[..., 1], st[..., 2], self.size[:, None, 0],
                                            self.size[:, None, 1]))
        # scripted pedestrians
        self.p_ids, self.p_types, self.p_size = ag.ids[scripted], ag.types[scripted], ag.size[scripted]
        path = ag.ped_path[scripted]
        self.p_start, self.p_end = path[:, :2], path[:, 2:]
        self.p_cross = np.maximum(ag.cross_time[scripted], 1e-3)
        self.p_trigger = ag.trigger_distance[scripted]
        d = self.p_end - self.p_start
        self.p_heading = np.arctan2(d[:, 1], d[:, 0])
        # iteration at which each pedestrian started (nan: waiting); already walking at t = 0 in the log
        self.p_started = np.full(len(self.p_ids), np.nan)
        for m, row in enumerate(np.flatnonzero(scripted)):
            seen = np.flatnonzero(ag.valid[row, : HISTORY_STEPS + 1])
            if len(seen):
                self.p_started[m] = float(seen[0] - HISTORY_STEPS)
        self._paths: dict[int, LanePath | None] = {}
        self.iteration = 0
        self._cache_k = -1
        self._cache: tuple = ()

    def _ped_states(self) -> tuple[np.ndarray, Array]:
        """(visible ``[P]`` bool, states ``[P, 5]``) of the scripted pedestrians now."""
        k = self.iteration
        started = np.isfinite(self.p_started)
        frac = np.clip((k - np.nan_to_num(self.p_started)) * self.dt / self.p_cross, 0.0, 1.0)
        frac = np.where(started, frac, 0.0)
        xy = self.p_start + frac[:, None] * (self.p_end - self.p_start)
        states = np.column_stack([xy, self.p_heading, np.zeros((len(xy), 2))])  # reported standing
        visible = started | self.show_waiting
        return visible, states

    def current(self) -> tuple[np.ndarray, np.ndarray, Array, Array, Array]:
        """(ids, types, size ``[O, 3]``, states ``[O, 5]``, outline ``[O, 6, 2]``) of the objects now."""
        if self._cache_k == self.iteration:
            return self._cache
        t = min(HISTORY_STEPS + self.iteration, self.num_steps - 1)
        m = self.valid[:, t]
        ids, types, size, states, outline = (self.ids[m], self.types[m], self.size[m], self.states[m, t],
                                             self.outline[m, t])
        if len(self.p_ids):
            vis, ps = self._ped_states()
            pc = box_corners(ps[vis, 0], ps[vis, 1], ps[vis, 2], self.p_size[vis, 0], self.p_size[vis, 1])
            ids = np.concatenate([ids, self.p_ids[vis]])
            types = np.concatenate([types, self.p_types[vis]])
            size = np.concatenate([size, self.p_size[vis]])
            states = np.concatenate([states, ps[vis]])
            outline = np.concatenate([outline, box_outline(pc)])
        self._cache_k, self._cache = self.iteration, (ids, types, size, states, outline)
        return self._cache

    def _ego_path(self, ego_state: Array) -> LanePath | None:
        """The route path from the ego's current lane (cached per lane), as the expert driver's."""
        lane = self.map.lane_at(ego_state[:2], float(ego_state[StateIdx.YAW]))
        if lane is None:
            return None
        if lane not in self._paths:
            try:
                lanes, kind = follow_route(self.map, lane, self.route, 0.0)
            except ValueError:
                lanes, kind = follow_route(self.map, lane, None, 300.0)
            self._paths[lane] = build_path(self.map, lanes, kind)
        return self._paths[lane]

    def advance(self, ego_state: Array) -> None:
        waiting = np.isnan(self.p_started) & np.isfinite(self.p_trigger)
        if waiting.any():
            path = self._ego_path(ego_state)
            if path is not None:
                pts = np.vstack([ego_state[None, :2], self.p_start[waiting]])
                s, _ = project_points(path.xy, path.s, pts)
                close = s[1:] - s[0] < self.p_trigger[waiting]
                # it appears at its start at the next iteration. The expert's trigger used its path
                # progress, which trails the logged rear axle by about one step, so this matches the log.
                self.p_started[np.flatnonzero(waiting)[close]] = float(self.iteration + 1)
        self.iteration += 1


# ---------------------------------------------------------------------------- IDM agents
class IDMObservation:
    """``reactive``: nuPlan's IDM agents (see the module docstring and docs/fidelity.md).

    Args:
        config: IDM and search parameters.
        trigger_pedestrians: start scripted pedestrians when the ego comes close (False: replay
            them as logged).
        show_waiting_pedestrians: observe scripted pedestrians while they wait at their start (the
            log and interPlan hide them until they start).
        seed: seed of the behaviour coin flips (default: the scenario seed).
    """

    name = "reactive"

    def __init__(self, config: IDMConfig | None = None, trigger_pedestrians: bool = True,
                 show_waiting_pedestrians: bool = False, seed: int | None = None) -> None:
        self.cfg = config or IDMConfig()
        self.trigger_pedestrians = trigger_pedestrians
        self.show_waiting = show_waiting_pedestrians
        self.seed = seed

    # ------------------------------------------------------------------ set-up
    def initialize(self, scenario: Scenario) -> None:
        """Build the agents from the frame at t = 0 (log index ``HISTORY_STEPS``)."""
        cfg, ag = self.cfg, scenario.agents
        self._map = scenario.map
        self._dt = scenario.dt
        self._iteration = 0
        self._rng = np.random.default_rng([int(scenario.seed if self.seed is None else self.seed), 0x1D])
        self._groups = [int(g) for g in scenario.light_groups]
        t0 = HISTORY_STEPS
        ego0 = EgoGeometry.of(scenario.ego[t0])
        lights0 = scenario.light_state_at(t0)

        # 1. Who is what: parked vehicles, IDM candidates, replayed objects, scripted pedestrians.
        vehicle = (ag.types == AgentType.VEHICLE) & ag.valid[:, t0]
        frozen = vehicle & (ag.behavior == Behavior.STOPPED)
        scripted = scripted_pedestrians(ag) & self.trigger_pedestrians
        replay = (ag.types != AgentType.VEHICLE) & ~scripted
        fr = np.flatnonzero(frozen)
        self._f_ids, self._f_size = ag.ids[fr], ag.size[fr]
        self._f_states = np.column_stack([ag.states[fr, t0, :3], np.zeros((len(fr), 2))])
        self._f_outline = box_outline(box_corners(*self._f_states[:, :3].T, self._f_size[:, 0], self._f_size[:, 1]))
        self._f_alive = np.ones(len(fr), bool)

        # 2. Snap the moving vehicles onto the lane closest in heading; unsnappable ones are replayed.
        snapped = []
        for row in np.flatnonzero(vehicle & ~frozen):
            lane = self._snap_lane(ag.states[row, t0], ag.lanes[row])
            if lane is None:
                replay[row] = True
            else:
                snapped.append((int(row), lane))
        self._open = _OpenLoop(scenario, np.flatnonzero(replay), scripted, self.show_waiting)

        # 3. Paths, progress and speed: nuPlan's agent starts at its full logged speed (the norm of
        #    its velocity, whatever its direction); NaN speeds become the ego speed.
        n = len(snapped)
        rows = np.array([r for r, _ in snapped], np.int64)
        self._ids, self._size = ag.ids[rows], ag.size[rows].reshape(n, 3)
        self._half_length, self._half_width = self._size[:, 0] / 2.0, self._size[:, 1] / 2.0
        self._paths = AgentPaths(self._map, n, cfg.path_spacing, cfg, {g: k for k, g in enumerate(self._groups)})
        self._s, self._v = np.zeros(n), np.zeros(n)
        for i, (row, lane) in enumerate(snapped):
            logged = list(ag.lanes[row])
            self._paths.preferred[i] = logged[logged.index(lane) + 1:] if lane in logged else logged
            self._paths.set_lanes(i, [lane])
            ln = self._map.lanes[lane]
            st = ag.states[row, t0]
            s_lane, _ = project_points(ln.centerline, ln.s, st[None, :2])
            self._s[i] = float(s_lane[0])
            v = float(np.hypot(st[3], st[4]))
            self._v[i] = v if np.isfinite(v) else max(ego0.speed, 0.0)
            self._paths.extend(i, self._s[i], lights0)
        self._behavior = np.asarray(ag.behavior[rows], np.int64).reshape(n)
        self._alive = np.ones(n, bool)
        self._update_pose()

        # 4. nuPlan's initial filters: overlaps, then the radius around the ego.
        self._drop_overlapping(ego0)
        self._remove_far(ego0)

    def _snap_lane(self, state: Array, logged: tuple[int, ...]) -> int | None:
        """The lane or connector under the agent closest in heading (logged lanes preferred)."""
        if not np.isfinite(state[:3]).all():
            return None
        xy, yaw = state[:2], float(state[2])
        cands = self._map.lanes_containing(xy) or self._map.lanes_near(xy, 2.0)
        best, best_cost = None, np.inf
        for lid in cands:
            lane = self._map.lanes[lid]
            if lane.lane_type == LaneType.BIKE:
                continue
            s, lat = project_points(lane.centerline, lane.s, xy[None])
            dh = abs(float(wrap_angle(np.interp(s[0], lane.s, np.unwrap(lane.headings)) - yaw)))
            cost = dh + 0.2 * abs(float(lat[0])) - (0.3 if lid in logged else 0.0)
            if dh < np.pi / 2 and cost < best_cost:
                best, best_cost = lid, cost
        return best

    def _drop_overlapping(self, ego: EgoGeometry) -> None:
        """Agents whose snapped box overlaps the ego, a replayed object, a parked vehicle or an
        earlier agent are dropped (nuPlan's IDM agent builder)."""
        corners = self._corners()
        fixed = np.concatenate([ego.corners[None], self._f_outline[:, :4], self._open.current()[4][:, :4]])
        for i in range(len(self._ids)):
            others = np.concatenate([fixed, corners[:i][self._alive[:i]]])
            if overlap_one_many(corners[i], others).any():
                self._alive[i] = False

    # ------------------------------------------------------------------ per-step helpers
    def _update_pose(self) -> None:
        self._x, self._y, self._tx, self._ty, self._k = self._paths.pose(self._s)

    def _corners(self) -> Array:
        """``[N, 4, 2]`` agent boxes (centre on the path at ``s``, heading along the path)."""
        return oriented_boxes(self._x, self._y, self._tx, self._ty, self._half_length, self._half_width)

    def _remove_far(self, ego: EgoGeometry) -> None:
        r2 = self.cfg.radius**2
        self._alive &= (self._x - ego.cx) ** 2 + (self._y - ego.cy) ** 2 <= r2
        if len(self._f_ids):
            self._f_alive &= (self._f_states[:, 0] - ego.cx) ** 2 + (self._f_states[:, 1] - ego.cy) ** 2 <= r2

    def _ego_objects(self, ego: EgoGeometry) -> tuple[Array, Array]:
        """Outline ``[E, 6, 2]`` and velocity ``[E, 2]`` of the ego entries (nuPlan: the box)."""
        return box_outline(ego.corners)[None], ego.velocity[None]

    def _ego_rules(self, ego: EgoGeometry, corners: Array, candidate: np.ndarray) -> None:
        """Hook for interPlan's behaviour rules (edits ``candidate`` in place); nuPlan has none."""

    def _lead_speed_rule(self, lead: np.ndarray, v_lead: Array) -> Array:
        """Hook for interPlan's CAUTIOUS rule on the lead speed."""
        return v_lead

    # ------------------------------------------------------------------ the step
    def advance(self, ego_state: np.ndarray, light_states: dict[int, int]) -> None:
        """Move the world from iteration ``k`` to ``k + 1`` (ego state and lights at ``k``)."""
        ego = EgoGeometry.of(np.asarray(ego_state, dtype=np.float64))
        if len(self._ids):
            self._step_agents(ego, light_states)
        if self.trigger_pedestrians:
            self._open.advance(np.asarray(ego_state, dtype=np.float64))
        else:
            self._open.iteration += 1
        self._iteration += 1
        if len(self._ids):
            # nuPlan: extend the route lane by lane while less than 20 m + v_target x headway remains
            paths = self._paths
            for i in np.flatnonzero(self._alive & paths.needs_extension(self._s)):
                paths.extend(i, self._s[i], light_states)
            # a path without successors ends at the map edge: the agent leaves the scene there
            self._alive &= ~((paths.dead_end | paths.at_edge) & (self._s >= paths.length))
            self._update_pose()
        self._remove_far(ego)

    def _step_agents(self, ego: EgoGeometry, light_states: dict[int, int]) -> None:
        """One IDM step of every agent, as nuPlan's ``IDMAgentManager.propagate_agents``:

        1. the objects: ego entries, the agents (box plus a footprint reaching ``v x headway``
           ahead along their own path), parked vehicles, replayed objects, scripted pedestrians;
        2. the lead: the nearest object on the agent's path to go (buffered by half its width), at
           the distance from the agent's own projected footprint (its bumper gap less
           ``v x headway``), with the ego's or an IDM agent's speed along the path, 0 for any other
           object; red connectors on the path are stop lines at speed 0;
        3. free road: the end of the path is a stopped obstacle (a dead end at the map edge is not:
           the agent leaves the scene there, see docs/fidelity.md);
        4. IDM towards the speed limit of the path's last lane, forward Euler.
        """
        cfg, paths = self.cfg, self._paths
        n = len(self._ids)
        # 1. Objects.
        corners = self._corners()
        reach = self._v * cfg.headway
        ex, ey, etx, ety, _ = paths.pose(self._s + self._half_length + reach)
        hx, hy = -ety * self._half_width, etx * self._half_width
        agent_pts = np.empty((n, 6, 2))
        agent_pts[:, :4] = corners
        agent_pts[:, 4, 0], agent_pts[:, 4, 1] = ex + hx, ey + hy
        agent_pts[:, 5, 0], agent_pts[:, 5, 1] = ex - hx, ey - hy
        e_pts, e_vel = self._ego_objects(ego)
        ol_pts = self._open.current()[4]
        points = np.concatenate([e_pts, agent_pts, self._f_outline, ol_pts])
        nf, no, ne = len(self._f_ids), len(ol_pts), len(e_pts)
        velocity = np.concatenate([e_vel, np.column_stack([self._v * self._tx, self._v * self._ty]),
                                   np.zeros((nf + no, 2))])
        present = np.concatenate([np.ones(ne, bool), self._alive, self._f_alive, np.ones(no, bool)])

        # 2. Candidate pairs from the window boxes, then the batched lead search over the path to go.
        s_front = self._s + self._half_length
        s_end = np.minimum(paths.length, s_front + cfg.lookahead)
        ahead = float(np.max(np.where(self._alive, s_end - s_front, 0.0), initial=0.0))
        wx, wy, wtx, wty, ws = paths.window(s_front - 2.0, int(np.ceil((ahead + 2.0) / cfg.path_spacing)) + 2)
        centres = points.mean(1)
        radii = np.sqrt(((points - centres[:, None]) ** 2).sum(-1).max(1))
        candidate = candidate_pairs(wx, wy, centres, radii, self._half_width)
        candidate &= present[None, :] & self._alive[:, None]
        candidate[np.arange(n), ne + np.arange(n)] = False
        self._ego_rules(ego, corners, candidate)
        gap, v_lead, lead = lead_search(wx, wy, wtx, wty, ws, cfg.path_spacing, s_front, self._half_width,
                                        points, velocity, candidate, s_end)
        v_lead = self._lead_speed_rule(lead, v_lead)
        gap = np.maximum(gap - reach, 0.0)  # from the projected footprint (inf stays inf)

        # Red connectors ahead on the path are stop lines at speed 0 (their start is the stop line).
        if self._groups:
            state = np.array([light_states.get(g, LightState.UNKNOWN) for g in self._groups], np.int64)
            red = (paths.stop_col >= 0) & (state[np.maximum(paths.stop_col, 0)] == LightState.RED)
            stop = np.where(red & (paths.stop_s >= s_front[:, None] - 0.1), paths.stop_s, np.inf).min(1)
            stop_gap = np.maximum(stop - s_front - reach, 0.0)
            use_stop = stop_gap < gap
            gap = np.where(use_stop, stop_gap, gap)
            v_lead = np.where(use_stop, 0.0, v_lead)

        # 3. Free road: the path end at speed 0 (nuPlan measures it from the front bumper).
        free = ~np.isfinite(gap) & ~(paths.dead_end | paths.at_edge)
        gap = np.where(free, paths.length - s_front, gap)
        v_lead = np.where(free, 0.0, v_lead)

        # 4. IDM with forward Euler (nuPlan): progress with the current speed, then the speed.
        acc = idm_acceleration(self._v, paths.end_limit(), gap, v_lead, cfg)
        alive = self._alive
        self._s = np.where(alive, self._s + self._v * self._dt, self._s)
        self._v = np.where(alive, np.maximum(self._v + acc * self._dt, 0.0), self._v)

    # ------------------------------------------------------------------ output
    def observe(self) -> AgentFrame:
        """Every object now: IDM agents, parked vehicles, replayed objects, started pedestrians."""
        ids, types, size, states, _ = self._open.current()
        parts = [(ids, types, size, states)]
        if len(self._ids):
            a = self._alive
            h = np.arctan2(self._ty[a], self._tx[a])
            v = self._v[a]
            parts.append((self._ids[a], np.full(len(v), AgentType.VEHICLE, np.int64), self._size[a],
                          np.column_stack([self._x[a], self._y[a], h, v * self._tx[a], v * self._ty[a]])))
        if len(self._f_ids):
            f = self._f_alive
            parts.append((self._f_ids[f], np.full(int(f.sum()), AgentType.VEHICLE, np.int64), self._f_size[f],
                          self._f_states[f]))
        ids, types, size, states = (np.concatenate(p) for p in zip(*parts))
        order = np.argsort(ids, kind="stable")
        return AgentFrame(ids[order], types[order], size[order], states[order])


class InterPlanObservation(IDMObservation):
    """``interplan``: interPlan's IDM modified agents with behaviours towards ``ego_expanded``.

    ``ego_expanded`` (the ego box stretched by its speed x 3 s, with square caps of half the ego
    width at both ends) is an extra obstacle for agent ``i``, by the scenario's behaviour letter
    (interPlan's ``IDM_agents_behavior``; scenarios without one take ``default_behavior``,
    interPlan's ASSERTIVE), when:

    - the ego is in the agent's lane: never (the ego box alone counts);
    - the ego is in another lane of the agent's roadblock: not when the ego is behind the agent;
      otherwise ASSERTIVE ignores it, MIXED ignores it on a fresh 50 % coin each step, CAUTIOUS
      and DEFAULT yield to it;
    - the ego is in another roadblock: DEFAULT ignores it, the others keep it unless it already
      overlaps the agent.

    An agent individually marked CAUTIOUS (interPlan's ``extra_agents_to_spawn``) whose lead is
    the ego (box or footprint) takes the ego's speed as 0. Our recipes give the traffic they spawn
    the scenario's letter (the generator's traffic model drives by it), which interPlan's density
    traffic does not carry (its per-agent metadata is DEFAULT): so an agent's own CAUTIOUS counts
    as an individual mark only where it differs from the scenario's letter.

    Args:
        default_behavior: the letter of scenarios without one (``assertive`` | ``cautious`` |
            ``mixed`` | ``default``); the other arguments as :class:`IDMObservation`.
    """

    name = "interplan"

    def __init__(self, config: IDMConfig | None = None, trigger_pedestrians: bool = True,
                 show_waiting_pedestrians: bool = False, seed: int | None = None,
                 default_behavior: str = "assertive") -> None:
        super().__init__(config, trigger_pedestrians, show_waiting_pedestrians, seed)
        letters = {b.name.lower(): b for b in (Behavior.ASSERTIVE, Behavior.CAUTIOUS, Behavior.MIXED, Behavior.DEFAULT)}
        if str(default_behavior).lower() not in letters:
            raise ValueError(f"observation.default_behavior must be one of {', '.join(letters)}, "
                             f"got '{default_behavior}'")
        self.default_behavior = letters[str(default_behavior).lower()]

    def initialize(self, scenario: Scenario) -> None:
        self._ego_lane: int | None = None
        # the scenario's letter as written (for the CAUTIOUS mark) and as the agents use it
        self._file_letter = int(scenario.agent_behavior)
        self._letter = int(self.default_behavior) if self._file_letter == Behavior.DEFAULT else self._file_letter
        super().initialize(scenario)

    def _expanded(self, ego: EgoGeometry) -> Array:
        return ego.stretched(max(ego.speed, 0.0) * self.cfg.expanded_horizon, cap=PACIFICA.width / 2.0)

    def _ego_objects(self, ego: EgoGeometry) -> tuple[Array, Array]:
        boxes = np.stack([ego.corners, self._expanded(ego)])
        return box_outline(boxes), np.stack([ego.velocity, ego.velocity])

    def _lane_of_ego(self, ego: EgoGeometry) -> int | None:
        """The ego's lane: kept while the box centre stays in the previous lane's polygon."""
        prev = self._ego_lane
        if prev is None or not shapely.contains_xy(self._map.lanes[prev].polygon, ego.cx, ego.cy):
            self._ego_lane = self._map.lane_at(np.array([ego.cx, ego.cy]), float(np.arctan2(ego.s, ego.c)))
        return self._ego_lane

    def _ego_rules(self, ego: EgoGeometry, corners: Array, candidate: np.ndarray) -> None:
        n = len(self._ids)
        coin = self._rng.random(n) < 0.5  # drawn every step for every agent: runs are reproducible
        paths = self._paths
        flat = paths.flat(self._k)
        ego_lane = self._lane_of_ego(ego)
        if ego_lane is None:
            same_lane = same_rb = np.zeros(n, bool)
        else:
            same_lane = paths.lane.take(flat) == ego_lane
            same_rb = ~same_lane & (paths.roadblock.take(flat) == self._map.lanes[ego_lane].roadblock)
        other = ~same_lane & ~same_rb
        letter = self._letter
        behind = (ego.cx - self._x) * self._tx + (ego.cy - self._y) * self._ty < 0.0
        if letter == Behavior.MIXED:
            yields = coin
        else:
            yields = np.full(n, letter in (Behavior.CAUTIOUS, Behavior.DEFAULT))
        keep = (same_rb & ~behind & yields) | (other & (letter != Behavior.DEFAULT))
        check = np.flatnonzero(keep & other & candidate[:, 1])
        if len(check):
            keep[check] &= ~overlap_one_many(self._expanded(ego), corners[check])
        candidate[:, 1] &= keep

    def _lead_speed_rule(self, lead: np.ndarray, v_lead: Array) -> Array:
        marked = (self._behavior == Behavior.CAUTIOUS) & (self._file_letter != Behavior.CAUTIOUS)
        return np.where(marked & (lead >= 0) & (lead <= 1), 0.0, v_lead)


# ---------------------------------------------------------------------------- registry
OBSERVATIONS: dict[str, type] = {
    "nonreactive": LogReplayObservation,
    "reactive": IDMObservation,
    "interplan": InterPlanObservation,
}


def build_observation(name: str, **params) -> Observation:
    """The observation called ``name`` (``nonreactive`` | ``reactive`` | ``interplan``).

    ``params`` go to the constructor of the IDM worlds: ``config`` (an :class:`IDMConfig` or a
    dict of its fields), ``trigger_pedestrians``, ``show_waiting_pedestrians`` and ``seed``.

    Raises:
        ValueError: unknown name (listing the valid ones).
    """
    if name not in OBSERVATIONS:
        raise ValueError(f"unknown observation '{name}'; valid observations: {', '.join(OBSERVATIONS)}")
    if isinstance(params.get("config"), dict):
        params = {**params, "config": IDMConfig(**params["config"])}
    return OBSERVATIONS[name](**params)
