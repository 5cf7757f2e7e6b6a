"""``log_replay``: the oracle that returns the expert log (nuPlan's log-future planner).

It is a sanity check of the simulator and the metrics: replayed through the two-stage
controller against its own (non-reactive) log, the expert should score close to 100. It is the
only planner that reads the scenario's future, by construction.
"""

from __future__ import annotations

import numpy as np

from sah_cli.scenario.scenario import HISTORY_STEPS, Scenario
from sah_cli.sim.types import PlannerInitialization, PlannerInput, Trajectory
from sah_cli.types import StateIdx


class LogReplayPlanner:
    """Returns the next ``horizon_s`` of the expert log at every call."""

    name = "log_replay"

    def __init__(self, scenario: Scenario, horizon_s: float = 8.0) -> None:
        if horizon_s <= 0:
            raise ValueError(f"log_replay: horizon_s must be positive, got {horizon_s}")
        self.scenario = scenario
        self.steps = int(round(horizon_s / scenario.dt))

    def initialize(self, init: PlannerInitialization) -> None:
        pass

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        ego = self.scenario.ego
        dt = self.scenario.dt
        want = HISTORY_STEPS + inp.iteration + np.arange(self.steps + 1)
        states = ego[np.minimum(want, len(ego) - 1)].copy()
        # past the end of the log: the last state continued at constant speed (a tracker looking
        # ahead must not see the expert stop where the recording stops)
        extra = want - (len(ego) - 1)
        beyond = extra > 0
        if beyond.any():
            last = ego[-1]
            d = last[StateIdx.VX] * dt * extra[beyond]
            states[beyond, StateIdx.X] = last[StateIdx.X] + d * np.cos(last[StateIdx.YAW])
            states[beyond, StateIdx.Y] = last[StateIdx.Y] + d * np.sin(last[StateIdx.YAW])
        return Trajectory(states=states, dt=dt)
