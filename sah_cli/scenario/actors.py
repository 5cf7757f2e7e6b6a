"""The road users of the expert driver (:mod:`sah_cli.scenario.driver`): its constants, per-driver
parameters, what the recipes ask it to simulate (vehicles, static objects, pedestrians, the ego's
bypass), the per-vehicle state it steps and the log it returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sah_cli.geometry import Array, smoothstep5
from sah_cli.scenario.paths import LanePath
from sah_cli.types import AgentType, Behavior

DT = 0.1
REAR_FRAC = 0.218  # rear bumper -> rear axle, as a fraction of the length (Pacifica 1.127 / 5.176)
CENTER_FRAC = 0.282  # rear axle -> box centre, as a fraction of the length (Pacifica 1.461 / 5.176)
EGO_DECEL_MAX = 4.0  # [m/s^2] (comfort bound: 4.05)
BLOCKING_LATERAL = 1.45  # [m] an object nearer than this to a lane centreline blocks the lane
NUDGE_MIN_EDGE = 0.7  # [m] a nudgeable object nearer than this to the centreline blocks the lane
NUDGE_CLEARANCE = 0.4  # [m] side clearance a vehicle keeps while nudging past an object
PACIFICA = dict(length=5.176, width=2.297, height=1.777, wheelbase=3.089)
GIVE_WAY_GAP = 4.5  # [s] a permissive offside turn waits while oncoming traffic is nearer in time
GIVE_WAY_COMMIT = 3.0  # [m] an offside turn that starts within this of the junction goes through
UNPOSTED_LIMIT = 13.0  # [m/s] the speed limit drivers assume on a lane without one



def lane_limit(lane) -> float:
    """``lane``'s speed limit [m/s], or :data:`UNPOSTED_LIMIT` where it has none."""
    return float(lane.speed_limit) if np.isfinite(lane.speed_limit) else UNPOSTED_LIMIT

@dataclass(frozen=True)
class DriverParams:
    """One driver's IDM/MOBIL parameters."""

    speed_factor: float = 1.0  # desired speed / speed limit
    headway: float = 1.5  # [s]
    a_max: float = 1.3  # [m/s^2]
    b_comf: float = 2.0  # [m/s^2]
    s0: float = 2.0  # [m]
    politeness: float = 0.3
    lc_threshold: float = 0.4  # [m/s^2] MOBIL incentive to change lanes for speed
    lc_duration: float = 4.0  # [s]
    lat_acc_max: float = 2.0  # [m/s^2]
    speed_lane_changes: bool = True


def sample_driver(rng: np.random.Generator, ego: bool = False) -> DriverParams:
    """Per-driver parameters: desired speed around the limit, headway 1-2 s, comfortable accelerations."""
    return DriverParams(
        # the ego drives like the human drivers of nuPlan's logs: around the limit, brisk launches
        speed_factor=float(rng.uniform(0.95, 1.03) if ego else rng.uniform(0.85, 1.03)),
        headway=float(rng.uniform(1.0, 2.0)),
        a_max=float(rng.uniform(1.3, 2.0) if ego else rng.uniform(1.0, 1.8)),
        b_comf=float(rng.uniform(1.6, 2.4)),
        s0=float(rng.uniform(1.8, 2.6)),
        politeness=float(rng.uniform(0.1, 0.5)),
        lc_threshold=float(rng.uniform(0.3, 0.8)),
        lc_duration=float(rng.uniform(3.0, 5.0)),
        lat_acc_max=float(rng.uniform(1.6, 2.2)),
    )


#: [m] a courteous driver (VehicleSpec.yields_to_merge) opens a gap for the merging ego only while
#: its front bumper is at least this far behind the ego's rear (nearer, it is already alongside)
MERGE_YIELD_MIN_GAP = 3.0


@dataclass
class VehicleSpec:
    """A vehicle to simulate: where it starts, where it goes, how it drives."""

    route: list[int]  # roadblock ids
    lane: int  # start lane (must be on the route)
    s: float  # start arc length in that lane (rear axle) [m]
    speed: float  # start speed [m/s]
    params: DriverParams = field(default_factory=DriverParams)
    length: float = 4.8
    width: float = 2.0
    height: float = 1.6
    behavior: Behavior = Behavior.DEFAULT
    is_ego: bool = False
    lane_changes: bool = True
    target_lanes: tuple[int, ...] = ()  # ego: lanes it must end up in (mandatory change)
    stop_at_end: bool = False  # stop at the end of the route instead of leaving
    # a scripted cut-in (regular scenarios' hard tail): from ``cut_in.time`` on, the vehicle
    # changes into ``cut_in.lane`` as soon as the gap to the car behind there allows, whatever
    # MOBIL says, and then slows to ``cut_in.speed_factor`` x the limit
    cut_in: CutIn | None = None
    agent_type: int = AgentType.VEHICLE  # what the log calls it (a cyclist: BICYCLE)
    lateral: float = 0.0  # [m] its constant offset from the lane centreline, + = left (a cyclist's kerb position)
    # the ego only: it also changes lanes for speed (MOBIL's optional changes), e.g. to overtake
    # a cyclist it cannot pass inside the lane; by default the expert ego changes lanes only where
    # its route or a bypass needs it
    overtakes: bool = False
    # a courteous driver (gen-14, the dense target lane of changing_lane): it opens a gap for an ego
    # that waits beside it to merge in (it follows the ego's position projected onto its lane as if
    # the ego were already in front of it, once that leaves it a gap of MERGE_YIELD_MIN_GAP)
    yields_to_merge: bool = False
    # a driver who must merge (gen-14, the ego of changing_lane with a dense target lane): while it
    # needs a lane change for its route it also follows the nearest car ahead in the lane it must
    # enter, so that it slows to that lane's speed and a gap comes alongside
    seeks_gap: bool = False


@dataclass(frozen=True)
class CutIn:
    """A scripted lane change in front of another vehicle (see :attr:`VehicleSpec.cut_in`)."""

    time: float  # [s from the log start] the earliest start of the change
    lane: int  # the lane it changes into (a neighbour of its start lane)
    min_gap: float  # [m] the gap to the follower there (bumper to bumper) it accepts
    duration: float  # [s] of the lateral move
    speed_factor: float | None = None  # its desired speed / limit after the change (None: unchanged)
    slow_rate: float = 2.0  # [m/s^2] how fast its desired speed falls to the new one
    deadline: float = 1e9  # [s from the log start] no change after this


@dataclass
class StaticSpec:
    """A static object or a stopped vehicle (box centre pose)."""

    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float
    agent_type: int
    behavior: Behavior = Behavior.STOPPED
    # a kerbside obstacle (a car parked or stopped sticking into the lane): vehicles shift away
    # from it inside their lane instead of stopping behind it, when its edge is at least
    # NUDGE_MIN_EDGE from the lane centreline
    nudge: bool = False


@dataclass
class PedestrianSpec:
    """A scripted pedestrian walking a straight line once started.

    It starts at ``start_time`` [s from the log start], or, when ``trigger_distance`` is set, once
    the ego is within that distance of ``start`` along the ego path.
    """

    start: Array
    end: Array
    speed: float  # [m/s]
    start_time: float = 0.0
    trigger_distance: float | None = None
    length: float = 0.79
    width: float = 0.9
    height: float = 1.79


@dataclass
class BypassSpec:
    """How the ego passes stopped obstacles that block its lane."""

    obstacles: tuple[int, ...]  # indices into the statics list
    offset: float  # lateral offset of the pass [m], positive = left of travel
    side_lanes: tuple[int, ...] = ()  # lanes the pass occupies (neighbour or oncoming lanes)
    margin: float = 3.0  # [m] clearance before and after the obstacles
    pedestrians: tuple[int, ...] = ()  # pedestrians inside the obstacle zone (a construction worker)


@dataclass
class WorldLog:
    """What :func:`~sah_cli.scenario.driver.simulate` returns: per-step states of every simulated road user."""

    ego: Array  # [T, S] rear-axle ego states
    vehicles: Array  # [Nv, T, 5] box centre x, y, yaw, vx, vy (non-ego vehicles)
    vehicle_valid: np.ndarray  # [Nv, T]
    vehicle_lanes: list[tuple[int, ...]]
    pedestrians: Array  # [Np, T, 5]
    pedestrian_valid: np.ndarray  # [Np, T]
    ego_lanes: tuple[int, ...]
    ego_lane_per_step: np.ndarray  # [T] lane id the ego is on
    ego_path_s: Array  # [T] progress along its final path


@dataclass(eq=False)
class Vehicle:
    """One vehicle as the expert driver steps it: path and progress, speed, the lane change in
    progress, the bicycle pose it tracks its reference with, the junctions it committed to."""

    spec: VehicleSpec
    path: LanePath
    s: float
    v: float
    index: int = 0
    a: float = 0.0
    valid: bool = True
    # lane change state
    lc_t0: float = -1e9
    lc_d0: float = 0.0
    lc_T: float = 4.0
    old_path: LanePath | None = None
    old_ds: float = 0.0
    last_lc: float = -1e9
    # bicycle state (rear axle)
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    steer: float = 0.0
    committed: set = field(default_factory=set)
    lanes_used: list = field(default_factory=list)
    cut_in_done: bool = False
    slow_down: tuple[float, float, float] | None = None  # (start time, start speed, rate [m/s^2]) of a
    # gentle slow-down to a lower desired speed (the desired speed falls at ``rate``, not at once)

    @property
    def front(self) -> float:
        return (1.0 - REAR_FRAC) * self.spec.length

    @property
    def back(self) -> float:
        return REAR_FRAC * self.spec.length

    def lc_offset(self, t: float) -> float:
        u = (t - self.lc_t0) / self.lc_T
        if u >= 1.0:
            return 0.0
        return float(self.lc_d0 * (1.0 - smoothstep5(u)))

    def changing(self, t: float) -> bool:
        return t - self.lc_t0 < self.lc_T


class Occupants(list):
    """The per-step occupant list, also indexed by lane."""

    def __init__(self, items) -> None:
        super().__init__(items)
        self.by_lane: dict[int, list] = {}
        for e in self:
            self.by_lane.setdefault(e[0], []).append(e)
