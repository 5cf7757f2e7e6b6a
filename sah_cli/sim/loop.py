"""The closed-loop simulation of one scenario at 10 Hz.

At iteration ``k`` (time ``k dt``) the planner gets a frozen :class:`PlannerInput` built from the
simulated ego history and the objects the observation reports now (within the observation
radius); it returns a :class:`Trajectory`; the controller moves the ego one step along it and the
observation moves the other road users. The planner never sees the log's future.

Timing: every planner call is timed with ``perf_counter``; the loop's own work (observation,
controller, bookkeeping) is timed separately so that the simulation overhead can be benchmarked.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from sah_cli.geometry import project_points
from sah_cli.scenario.scenario import HISTORY_STEPS, Scenario
from sah_cli.sim.types import (
    PACIFICA,
    AgentFrame,
    AgentHistory,
    Planner,
    PlannerInitialization,
    PlannerInput,
    SimRun,
    Trajectory,
    rear_axle_to_center,
)
from sah_cli.types import SahError

OBSERVATION_RADIUS = 100.0  # [m] objects the planner sees (nuPlan / interPlan)
HISTORY_SAMPLES = HISTORY_STEPS + 1  # 2 s + now
GOAL_TOLERANCE = 0.1  # [m] interPlan's early stop: projection past the goal's minus 0.1 m


class PlannerError(SahError):
    """The planner raised or returned an unusable trajectory."""


@dataclass
class RunInfo:
    """What the loop measured besides the run itself."""

    planner_ms: list[float] = field(default_factory=list)
    overhead_ms: list[float] = field(default_factory=list)
    modes: list[str | None] = field(default_factory=list)
    trajectories: list[Trajectory] = field(default_factory=list)  # kept only when asked (logs)
    frames: list[dict] = field(default_factory=list)  # the planner's per-call trace (``frame_record``), if any

    @property
    def planner_calls(self) -> int:
        return len(self.planner_ms)

    def mode_fraction(self, mode: str) -> float:
        """Fraction of calls in which the planner reported ``mode`` (nan when it reports none)."""
        known = [m for m in self.modes if m is not None]
        if not known:
            return float("nan")
        return sum(m == mode for m in known) / len(known)


class _GoalCheck:
    """interPlan's early stop: the ego's projection on the expert reference passes the goal's."""

    def __init__(self, scenario: Scenario) -> None:
        ref = scenario.expert_reference[:, :2]
        seg = np.linalg.norm(np.diff(ref, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-6])
        self.xy = ref[keep]
        self.s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-6])])
        self.enabled = scenario.early_stop and len(self.xy) >= 2
        if self.enabled:
            self.s_goal = float(project_points(self.xy, self.s, scenario.goal[None, :2])[0][0])

    def reached(self, ego_state: np.ndarray) -> bool:
        if not self.enabled:
            return False
        s_ego = float(project_points(self.xy, self.s, ego_state[None, :2])[0][0])
        return s_ego >= self.s_goal - GOAL_TOLERANCE


@contextmanager
def collector_frozen() -> Iterator[None]:
    """Collect cyclic garbage now, then exempt every surviving object from the collector until the end.

    A full (generation-2) collection walks every tracked object of the process: with a scenario,
    the map, a torch model and the observation in memory that took up to 200 ms, and it fell
    inside whichever planner call happened to allocate at the time (measured: 12 such pauses in
    8 interplan scenarios, 1.4 s in all). Frozen, the long-lived objects are skipped and only what
    the run creates is scanned. Reference counting still frees them; unfreezing at the end hands
    them back to the collector, so nothing leaks across scenarios.
    """
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def run_scenario(scenario: Scenario, planner: Planner, observation, controller, *,
                 radius: float = OBSERVATION_RADIUS, max_steps: int | None = None,
                 keep_trajectories: bool = False, on_step=None) -> tuple[SimRun, RunInfo]:
    """Simulate ``scenario`` in closed loop (with the collector's long-lived objects frozen:
    :func:`collector_frozen`).

    Args:
        planner: a :class:`Planner`; ``initialize`` is called here.
        observation: an object with ``initialize(scenario)``, ``observe() -> AgentFrame`` and
            ``advance(ego_state, light_states)`` (see ``sah_cli.sim.observations``).
        controller: an object with ``reset(state)`` and ``step(state, trajectory, dt) -> state``.
        max_steps: stop after this many iterations (default: the scenario's duration).
        keep_trajectories: keep every returned trajectory in ``RunInfo`` (for logs).
        on_step: optional callback ``(k, ego_state, frame, trajectory)`` (log writers).

    Returns:
        (run, info): the simulated history and the timings/modes.

    Raises:
        PlannerError: the planner raised or returned a non-finite trajectory.
    """
    with collector_frozen():
        return _simulate(scenario, planner, observation, controller, radius, max_steps, keep_trajectories, on_step)


def _simulate(scenario: Scenario, planner: Planner, observation, controller, radius: float, max_steps: int | None,
              keep_trajectories: bool, on_step) -> tuple[SimRun, RunInfo]:
    dt = scenario.dt
    n_iter = int(round(scenario.duration_s / dt))
    if max_steps is not None:
        n_iter = min(n_iter, int(max_steps))
    planner.initialize(PlannerInitialization(map=scenario.map, route=scenario.route, goal=scenario.goal, dt=dt))
    observation.initialize(scenario)
    history = [row.copy() for row in scenario.ego_history]
    state = history[-1].copy()
    controller.reset(state)
    goal = _GoalCheck(scenario)
    ego_states = [state.copy()]
    frames: list[AgentFrame] = [observation.observe()]
    info = RunInfo()
    record = getattr(planner, "frame_record", None)  # optional: what the planner did at each call
    ended_early = False
    for k in range(n_iter):
        t_start = time.perf_counter()
        step = HISTORY_STEPS + k
        lights = scenario.light_state_at(step)
        centre = rear_axle_to_center(state, PACIFICA)[:2]
        frame = frames[-1]
        inp = PlannerInput(iteration=k, time_s=k * dt, ego_history=np.stack(history[-HISTORY_SAMPLES:]),
                           agents=frame.within(centre, radius), light_states=lights, map=scenario.map,
                           route=scenario.route, goal=scenario.goal, dt=dt)
        t0 = time.perf_counter()
        try:
            traj = planner.compute_trajectory(inp)
        except SahError:
            raise
        except Exception as exc:  # the planner's own bug: recorded as this scenario's failure
            raise PlannerError(f"planner {getattr(planner, 'name', '?')} raised at step {k}: "
                               f"{type(exc).__name__}: {exc}") from exc
        t1 = time.perf_counter()
        if not isinstance(traj, Trajectory) or not traj.is_finite():
            raise PlannerError(f"planner {getattr(planner, 'name', '?')} returned a non-finite trajectory "
                               f"at step {k}")
        info.planner_ms.append((t1 - t0) * 1e3)
        info.modes.append(traj.mode)
        if record is not None:
            info.frames.append({**record(), "wall_ms": (t1 - t0) * 1e3})
        if keep_trajectories:
            info.trajectories.append(traj)
        if on_step is not None:
            on_step(k, state, frame, traj)
        new_state = controller.step(state, traj, dt)
        observation.advance(state, lights)
        state = np.asarray(new_state, dtype=np.float64)
        history.append(state.copy())
        ego_states.append(state.copy())
        frames.append(observation.observe())
        info.overhead_ms.append((time.perf_counter() - t_start - (t1 - t0)) * 1e3)
        if goal.reached(state):
            ended_early = k + 1 < n_iter
            break
    n = len(ego_states)
    run = SimRun(ego=np.stack(ego_states), agents=AgentHistory.from_frames(frames),
                 light_states=scenario.light_states[HISTORY_STEPS:HISTORY_STEPS + n], dt=dt,
                 ended_early=ended_early)
    return run, info
