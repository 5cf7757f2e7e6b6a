"""The ``Scenario`` value: everything a closed-loop run, its metrics and its reactive agents need.

Time axis: a scenario log has ``num_steps = HISTORY_STEPS + duration_s / dt + 1`` samples at
``dt = 0.1 s``. Index ``HISTORY_STEPS`` (20) is t = 0, the start of the simulation; the 21 samples
before and including it are the 2 s of history the planner gets at its first call.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from sah_cli.map.model import RoadMap
from sah_cli.types import AGENT_STATE_DIM, EGO_STATE_DIM, AgentType, Behavior

DT = 0.1  # [s]
HISTORY_STEPS = 20  # 2 s of history before t = 0


def _readonly(arr: np.ndarray, dtype, shape_tail: tuple[int, ...] | None, name: str) -> np.ndarray:
    arr = np.array(arr, dtype=dtype, copy=True)
    if shape_tail is not None and arr.shape[arr.ndim - len(shape_tail):] != shape_tail:
        raise ValueError(f"{name}: expected trailing shape {shape_tail}, got {arr.shape}")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class AgentTracks:
    """All non-ego objects of a log, struct-of-arrays over ``N`` agents and ``T`` steps.

    Attributes:
        ids: ``[N]`` int agent ids (unique in the scenario).
        types: ``[N]`` :class:`AgentType`.
        size: ``[N, 3]`` length, width, height [m].
        states: ``[N, T, 5]`` x, y, yaw, vx, vy (box centre, global velocity) - see ``AgentIdx``.
        valid: ``[N, T]`` whether the agent exists at that step.
        behavior: ``[N]`` :class:`Behavior` (interPlan IDM behaviour; STOPPED for parked obstacles).
        lanes: per agent, the lane ids it follows in the log (empty for non-vehicles).
        trigger_distance: ``[N]`` [m] for pedestrians that start walking once the ego is this close
            along its lane (nan: not triggered).
        ped_path: ``[N, 4]`` x0, y0, x1, y1 of a scripted pedestrian's straight walk (nan otherwise).
        cross_time: ``[N]`` [s] time a triggered pedestrian needs for its walk (nan otherwise).
    """

    ids: np.ndarray
    types: np.ndarray
    size: np.ndarray
    states: np.ndarray
    valid: np.ndarray
    behavior: np.ndarray
    lanes: tuple[tuple[int, ...], ...]
    trigger_distance: np.ndarray
    ped_path: np.ndarray
    cross_time: np.ndarray

    def __post_init__(self) -> None:
        n = len(np.asarray(self.ids))
        object.__setattr__(self, "ids", _readonly(self.ids, np.int64, None, "ids"))
        object.__setattr__(self, "types", _readonly(self.types, np.int64, None, "types"))
        object.__setattr__(self, "size", _readonly(self.size, np.float64, (3,), "size"))
        object.__setattr__(self, "states", _readonly(self.states, np.float64, (AGENT_STATE_DIM,), "states"))
        object.__setattr__(self, "valid", _readonly(self.valid, bool, None, "valid"))
        object.__setattr__(self, "behavior", _readonly(self.behavior, np.int64, None, "behavior"))
        object.__setattr__(self, "trigger_distance", _readonly(self.trigger_distance, np.float64, None, "trigger"))
        object.__setattr__(self, "ped_path", _readonly(self.ped_path, np.float64, (4,), "ped_path"))
        object.__setattr__(self, "cross_time", _readonly(self.cross_time, np.float64, None, "cross_time"))
        object.__setattr__(self, "lanes", tuple(tuple(int(x) for x in ln) for ln in self.lanes))
        for name in ("types", "size", "states", "valid", "behavior", "trigger_distance", "ped_path",
                     "cross_time"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"AgentTracks.{name} has {len(getattr(self, name))} rows, expected {n}")
        if len(self.lanes) != n:
            raise ValueError("AgentTracks.lanes must have one entry per agent")
        if self.states.ndim != 3 or self.valid.shape != self.states.shape[:2]:
            raise ValueError("AgentTracks.states must be [N, T, 5] with valid [N, T]")
        if not np.isfinite(self.states[self.valid]).all():
            raise ValueError("AgentTracks.states has non-finite values at valid steps")

    @property
    def num_agents(self) -> int:
        return len(self.ids)

    @property
    def num_steps(self) -> int:
        return self.states.shape[1]

    @staticmethod
    def empty(num_steps: int) -> AgentTracks:
        return AgentTracks(
            ids=np.zeros(0, np.int64), types=np.zeros(0, np.int64), size=np.zeros((0, 3)),
            states=np.zeros((0, num_steps, AGENT_STATE_DIM)), valid=np.zeros((0, num_steps), bool),
            behavior=np.zeros(0, np.int64), lanes=(), trigger_distance=np.zeros(0),
            ped_path=np.zeros((0, 4)), cross_time=np.zeros(0),
        )

    def of_type(self, *types: AgentType) -> np.ndarray:
        """Boolean mask ``[N]`` of agents of the given types."""
        return np.isin(self.types, [int(t) for t in types])

    def stopped(self) -> np.ndarray:
        return self.behavior == Behavior.STOPPED


@dataclass(frozen=True, eq=False)
class Scenario:
    """One benchmark scenario: map, expert ego log, agents, lights, route and goal.

    Attributes:
        id: ``<split>/<type>/<index>``.
        type: scenario type (one of ``NUPLAN_TYPES`` or ``LONG_TAIL_TYPES``, or ``av2``).
        town: town name (``boston`` ...), or the real-data city.
        seed: generator seed.
        duration_s: simulated duration (after the 2 s history).
        map: the (cropped) :class:`RoadMap`.
        ego: ``[T, S]`` expert ego log (rear axle; see ``StateIdx``), history included.
        agents: :class:`AgentTracks` over the same ``T`` steps.
        light_groups: ``[G]`` light-group ids of the map, and ``light_states`` ``[T, G]`` uint8.
        route: roadblock ids from the ego start to the goal.
        goal: ``[3]`` goal pose (x, y, yaw).
        goal_lanes: lanes that count as "the goal lane" (long-tail lane-change types) or the
            lanes of the final roadblock.
        expert_reference: ``[K, 3]`` reference poses for the progress metric from t = 0 on (the
            expert log for regular types; the route centerline at the speed limit for long-tail).
        obstacle_points: ``[M, 2]`` points the ego must get past ("ego sorts" metrics): the cones,
            the stopped vehicles, or the pedestrians' end points. Empty for other types.
        agent_behavior: interPlan behaviour of the traffic in this scenario.
        early_stop: the run ends when the ego passes the goal (long-tail types).
        meta: free-form JSON-serialisable facts about the recipe (gaps, densities, ...).
    """

    id: str
    type: str
    town: str
    seed: int
    duration_s: float
    map: RoadMap
    ego: np.ndarray
    agents: AgentTracks
    light_groups: np.ndarray
    light_states: np.ndarray
    route: tuple[int, ...]
    goal: np.ndarray
    goal_lanes: tuple[int, ...]
    expert_reference: np.ndarray
    obstacle_points: np.ndarray
    agent_behavior: Behavior = Behavior.DEFAULT
    early_stop: bool = False
    dt: float = DT
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "ego", _readonly(self.ego, np.float64, (EGO_STATE_DIM,), "ego"))
        object.__setattr__(self, "light_groups", _readonly(self.light_groups, np.int64, None, "light_groups"))
        object.__setattr__(self, "light_states", _readonly(self.light_states, np.uint8, None, "light_states"))
        object.__setattr__(self, "goal", _readonly(self.goal, np.float64, (3,), "goal"))
        object.__setattr__(self, "expert_reference", _readonly(self.expert_reference, np.float64, (3,),
                                                               "expert_reference"))
        object.__setattr__(self, "obstacle_points", _readonly(
            np.asarray(self.obstacle_points, dtype=np.float64).reshape(-1, 2), np.float64, (2,), "obstacles"))
        object.__setattr__(self, "route", tuple(int(r) for r in self.route))
        object.__setattr__(self, "goal_lanes", tuple(int(r) for r in self.goal_lanes))
        if self.duration_s <= 0:
            raise ValueError(f"scenario {self.id}: duration must be positive, got {self.duration_s}")
        t = self.num_steps
        if self.ego.shape[0] != t:
            raise ValueError(f"scenario {self.id}: ego log has {self.ego.shape[0]} steps, expected {t}")
        if self.agents.num_steps != t:
            raise ValueError(f"scenario {self.id}: agent tracks have {self.agents.num_steps} steps, expected {t}")
        if self.light_states.shape != (t, len(self.light_groups)):
            raise ValueError(f"scenario {self.id}: light_states must be [{t}, {len(self.light_groups)}]")
        if not np.isfinite(self.ego).all():
            raise ValueError(f"scenario {self.id}: ego log has non-finite values")

    @property
    def num_steps(self) -> int:
        """Samples in the log: history + simulated steps + the start sample."""
        return HISTORY_STEPS + int(round(self.duration_s / self.dt)) + 1

    @property
    def start_index(self) -> int:
        return HISTORY_STEPS

    @property
    def ego_history(self) -> np.ndarray:
        """``[21, S]`` the 2 s history up to and including t = 0."""
        return self.ego[: HISTORY_STEPS + 1]

    @property
    def ego_future(self) -> np.ndarray:
        """``[T - 20, S]`` the expert log from t = 0 on."""
        return self.ego[HISTORY_STEPS:]

    @property
    def is_long_tail(self) -> bool:
        return self.early_stop

    def light_state_at(self, step: int) -> dict[int, int]:
        """``{group id: LightState}`` at log index ``step``."""
        row = self.light_states[min(step, self.num_steps - 1)]
        return {int(g): int(s) for g, s in zip(self.light_groups, row)}

    @cached_property
    def digest(self) -> str:
        """Content hash (sha256, 16 hex) of everything that defines the scenario."""
        h = hashlib.sha256()
        h.update(json.dumps({
            "id": self.id, "type": self.type, "town": self.town, "seed": self.seed,
            "duration": self.duration_s, "route": self.route, "goal_lanes": self.goal_lanes,
            "behavior": int(self.agent_behavior), "early_stop": self.early_stop,
            "lanes": self.agents.lanes, "map": self.map.name, "map_lanes": len(self.map.lanes),
            "meta": self.meta,
        }, sort_keys=True, default=str).encode())
        for arr in (self.ego, self.agents.ids, self.agents.types, self.agents.size, self.agents.states,
                    self.agents.valid, self.agents.behavior, self.agents.trigger_distance,
                    self.agents.ped_path, self.agents.cross_time, self.light_groups, self.light_states,
                    self.goal, self.expert_reference, self.obstacle_points):
            # rounding makes the digest robust to last-bit float noise across platforms
            a = np.round(arr, 6) if arr.dtype.kind == "f" else arr
            h.update(np.ascontiguousarray(np.nan_to_num(a, nan=-9999.0)).tobytes())
        for lid in sorted(self.map.lanes):
            h.update(np.round(self.map.lanes[lid].centerline, 4).tobytes())
        return h.hexdigest()[:16]
