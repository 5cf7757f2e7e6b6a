"""The values that cross the simulation seams: vehicle parameters, planner input/output, observed
agents and the history of a closed-loop run.

Everything here is a frozen dataclass of numpy arrays (made read-only), so a planner can never
mutate the simulator's state, and a run can be handed to the metrics as one value.

Conventions: ego states are ``[.., S]`` rows indexed by :class:`sah_cli.types.StateIdx` (rear axle,
body-frame velocity/acceleration); agent states are ``[.., 5]`` rows indexed by
:class:`sah_cli.types.AgentIdx` (box centre, global velocity).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from sah_cli.map.model import RoadMap
from sah_cli.types import AGENT_STATE_DIM, EGO_STATE_DIM


def _frozen(arr, dtype=np.float64) -> np.ndarray:
    out = np.array(arr, dtype=dtype, copy=True)
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class VehicleParameters:
    """Ego vehicle geometry (nuPlan's Chrysler Pacifica, pdm_nuplan_facts.md A.10)."""

    width: float = 2.297
    front_length: float = 4.049  # rear axle -> front bumper [m]
    rear_length: float = 1.127  # rear axle -> rear bumper [m]
    wheel_base: float = 3.089
    cog_position_from_rear_axle: float = 1.67
    height: float = 1.777

    @property
    def length(self) -> float:
        return self.front_length + self.rear_length

    @property
    def rear_axle_to_center(self) -> float:
        """Distance from the rear axle to the box centre along the heading (1.461 m)."""
        return self.length / 2.0 - self.rear_length

    @property
    def half_width(self) -> float:
        return self.width / 2.0


PACIFICA = VehicleParameters()


def rear_axle_to_center(states: np.ndarray, params: VehicleParameters = PACIFICA) -> np.ndarray:
    """``[..., >=3]`` rear-axle poses -> ``[..., 3]`` box-centre poses (x, y, yaw)."""
    states = np.asarray(states, dtype=np.float64)
    yaw = states[..., 2]
    d = params.rear_axle_to_center
    return np.stack([states[..., 0] + d * np.cos(yaw), states[..., 1] + d * np.sin(yaw), yaw], axis=-1)


@dataclass(frozen=True, eq=False)
class AgentFrame:
    """The objects observed at one step (``N`` of them).

    Attributes:
        ids: ``[N]`` int64 track ids (stable over a run).
        types: ``[N]`` int64 :class:`sah_cli.types.AgentType`.
        size: ``[N, 3]`` length, width, height [m].
        states: ``[N, 5]`` x, y, yaw, vx, vy (box centre, global velocity).
    """

    ids: np.ndarray
    types: np.ndarray
    size: np.ndarray
    states: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", _frozen(self.ids, np.int64).reshape(-1))
        object.__setattr__(self, "types", _frozen(self.types, np.int64).reshape(-1))
        object.__setattr__(self, "size", _frozen(self.size).reshape(-1, 3))
        object.__setattr__(self, "states", _frozen(self.states).reshape(-1, AGENT_STATE_DIM))
        n = len(self.ids)
        if not (len(self.types) == len(self.size) == len(self.states) == n):
            raise ValueError("AgentFrame: ids, types, size and states must have the same length")

    def __len__(self) -> int:
        return len(self.ids)

    @staticmethod
    def empty() -> AgentFrame:
        return AgentFrame(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)),
                          np.zeros((0, AGENT_STATE_DIM)))

    def select(self, mask: np.ndarray) -> AgentFrame:
        """The frame restricted to a boolean or index selection."""
        return AgentFrame(self.ids[mask], self.types[mask], self.size[mask], self.states[mask])

    def within(self, xy: np.ndarray, radius: float) -> AgentFrame:
        """Objects whose centre is within ``radius`` of ``xy``."""
        d = np.hypot(self.states[:, 0] - xy[0], self.states[:, 1] - xy[1])
        return self.select(d <= radius)


@dataclass(frozen=True, eq=False)
class PlannerInitialization:
    """What a planner gets once, before the first call (nuPlan's ``PlannerInitialization``)."""

    map: RoadMap
    route: tuple[int, ...]  # roadblock ids
    goal: np.ndarray  # [3] x, y, yaw
    dt: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "goal", _frozen(self.goal).reshape(3))
        object.__setattr__(self, "route", tuple(int(r) for r in self.route))


@dataclass(frozen=True, eq=False)
class PlannerInput:
    """What a planner gets at each iteration. It never contains the future of the log.

    Attributes:
        iteration: 0-based simulation step.
        time_s: simulation time of the current state [s] (0 at the first call).
        ego_history: ``[H, S]`` the last ``H`` (21: 2 s + now) ego states, the last row is now.
        agents: objects observed now within the observation radius (100 m).
        light_states: ``{light group id: LightState}`` now; ``map.group_connectors`` maps a group
            to the lane connectors it controls.
        map, route, goal: as in :class:`PlannerInitialization`.
    """

    iteration: int
    time_s: float
    ego_history: np.ndarray
    agents: AgentFrame
    light_states: dict
    map: RoadMap
    route: tuple[int, ...]
    goal: np.ndarray
    dt: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "ego_history", _frozen(self.ego_history).reshape(-1, EGO_STATE_DIM))

    @property
    def ego_state(self) -> np.ndarray:
        """``[S]`` the current ego state."""
        return self.ego_history[-1]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A planner's output: ego states every ``dt`` from now (row 0 = the current state).

    Attributes:
        states: ``[K, S]`` rear-axle states; only x, y, yaw are required, the other columns may
            be zero (the two-stage controller re-derives speeds from the poses).
        dt: spacing [s] (0.1 s).
        commands: optional ``[K - 1, 2]`` (acceleration, steering rate) for ``command_replay``.
        mode: optional planner mode at this call (``"rule"``, ``"learning"``, ...), logged.
        proposals: optional ``[P, K', 3]`` candidate poses, logged for visualisation.
    """

    states: np.ndarray
    dt: float = 0.1
    commands: np.ndarray | None = None
    mode: str | None = None
    proposals: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        states = np.asarray(self.states, dtype=np.float64)
        if states.ndim != 2 or states.shape[0] < 2:
            raise ValueError(f"Trajectory: states must be [K >= 2, S], got {states.shape}")
        if states.shape[1] < EGO_STATE_DIM:
            pad = np.zeros((states.shape[0], EGO_STATE_DIM))
            pad[:, : states.shape[1]] = states
            states = pad
        object.__setattr__(self, "states", _frozen(states))
        if self.commands is not None:
            object.__setattr__(self, "commands", _frozen(self.commands).reshape(-1, 2))
        if self.proposals is not None:
            object.__setattr__(self, "proposals", _frozen(self.proposals))
        if self.dt <= 0:
            raise ValueError(f"Trajectory: dt must be positive, got {self.dt}")

    @property
    def horizon_s(self) -> float:
        return (len(self.states) - 1) * self.dt

    def is_finite(self) -> bool:
        return bool(np.isfinite(self.states[:, :3]).all())


class Planner(Protocol):
    """A motion planner: ``initialize`` once per scenario, then ``compute_trajectory`` each step."""

    name: str

    def initialize(self, init: PlannerInitialization) -> None: ...

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory: ...


@dataclass(frozen=True, eq=False)
class AgentHistory:
    """Every object seen during a run, struct-of-arrays over ``N`` objects and ``T`` steps.

    Attributes:
        ids: ``[N]``; types: ``[N]``; size: ``[N, 3]``;
        states: ``[N, T, 5]`` (zeros where not valid); valid: ``[N, T]``.
    """

    ids: np.ndarray
    types: np.ndarray
    size: np.ndarray
    states: np.ndarray
    valid: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "ids", _frozen(self.ids, np.int64).reshape(-1))
        object.__setattr__(self, "types", _frozen(self.types, np.int64).reshape(-1))
        object.__setattr__(self, "size", _frozen(self.size).reshape(-1, 3))
        states = _frozen(self.states)
        if states.ndim != 3:
            states = states.reshape(len(self.ids), -1, AGENT_STATE_DIM)
        object.__setattr__(self, "states", states)
        object.__setattr__(self, "valid", _frozen(self.valid, bool).reshape(states.shape[:2]))

    @property
    def num_steps(self) -> int:
        return self.states.shape[1]

    def frame(self, t: int) -> AgentFrame:
        m = self.valid[:, t]
        return AgentFrame(self.ids[m], self.types[m], self.size[m], self.states[m, t])

    @staticmethod
    def from_frames(frames: list[AgentFrame]) -> AgentHistory:
        """Stack per-step frames (ids may appear and disappear) into one history."""
        ids: dict[int, int] = {}
        types, sizes = [], []
        for fr in frames:
            for i, aid in enumerate(fr.ids):
                if int(aid) not in ids:
                    ids[int(aid)] = len(ids)
                    types.append(int(fr.types[i]))
                    sizes.append(fr.size[i])
        n, t = len(ids), len(frames)
        states = np.zeros((n, t, AGENT_STATE_DIM))
        valid = np.zeros((n, t), bool)
        for k, fr in enumerate(frames):
            if len(fr):
                rows = np.fromiter((ids[int(a)] for a in fr.ids), np.int64, len(fr))
                states[rows, k] = fr.states
                valid[rows, k] = True
        return AgentHistory(np.fromiter(ids.keys(), np.int64, n), np.array(types, np.int64),
                            np.array(sizes).reshape(n, 3), states, valid)


@dataclass(frozen=True, eq=False)
class SimRun:
    """The history of one closed-loop run: what the metrics score.

    Attributes:
        ego: ``[T, S]`` simulated ego states; row 0 is the start state (t = 0), row k is t = k dt.
        agents: the objects as simulated (log replay or reactive) over the same ``T`` steps.
        light_states: ``[T, G]`` light states per step (columns = ``scenario.light_groups``).
        dt: step [s].
        ended_early: the run stopped at the goal before the scenario's full duration.
    """

    ego: np.ndarray
    agents: AgentHistory
    light_states: np.ndarray
    dt: float = 0.1
    ended_early: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "ego", _frozen(self.ego).reshape(-1, EGO_STATE_DIM))
        object.__setattr__(self, "light_states", _frozen(self.light_states, np.uint8))
        if self.agents.num_steps != len(self.ego):
            raise ValueError(f"SimRun: agents have {self.agents.num_steps} steps, ego {len(self.ego)}")

    @property
    def num_steps(self) -> int:
        return len(self.ego)
