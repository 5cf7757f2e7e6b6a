"""Shared value types: the integer enums and index enums that cross every stage of the pipeline.

Arrays use SI units, world frame, float64, unless a name says otherwise. An ego state is a row of
``len(StateIdx)`` numbers (rear-axle reference, velocities and accelerations in the body frame, as
nuPlan's ``EgoState``). An agent state is a row of ``len(AgentIdx)`` numbers (box centre, global
velocity).
"""

from __future__ import annotations

from enum import IntEnum


class StateIdx(IntEnum):
    """Columns of an ego state array ``[..., S]`` (rear axle, body-frame velocity/acceleration)."""

    X = 0
    Y = 1
    YAW = 2
    VX = 3  # longitudinal velocity [m/s]
    VY = 4  # lateral velocity [m/s]
    AX = 5  # longitudinal acceleration [m/s^2]
    AY = 6  # lateral acceleration [m/s^2]
    STEER = 7  # tyre steering angle [rad]
    STEER_RATE = 8  # [rad/s]
    YAW_RATE = 9  # [rad/s]
    YAW_ACC = 10  # [rad/s^2]


EGO_STATE_DIM = len(StateIdx)


class AgentIdx(IntEnum):
    """Columns of an agent state array ``[..., 5]`` (box centre, global-frame velocity)."""

    X = 0
    Y = 1
    YAW = 2
    VX = 3
    VY = 4


AGENT_STATE_DIM = len(AgentIdx)


class AgentType(IntEnum):
    """Tracked object categories, numbered as nuPlan's ``TrackedObjectType``."""

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    TRAFFIC_CONE = 3
    BARRIER = 4
    CZONE_SIGN = 5
    GENERIC_OBJECT = 6


#: Categories that move (nuPlan's AGENT_TYPES without EGO); the others are static objects.
DYNAMIC_TYPES = frozenset({AgentType.VEHICLE, AgentType.PEDESTRIAN, AgentType.BICYCLE})
#: Vulnerable road users (nuPlan collision groups).
VRU_TYPES = frozenset({AgentType.PEDESTRIAN, AgentType.BICYCLE})


class Behavior(IntEnum):
    """How a traffic agent reacts to the ego (interPlan's IDM agent behaviours, plus STOPPED)."""

    DEFAULT = 0
    ASSERTIVE = 1
    CAUTIOUS = 2
    MIXED = 3
    STOPPED = 4


class LightState(IntEnum):
    """Traffic light status, numbered as nuPlan's ``TrafficLightStatusType``."""

    GREEN = 0
    YELLOW = 1
    RED = 2
    UNKNOWN = 3


class TurnKind(IntEnum):
    """Manoeuvre of a lane connector across an intersection (lanes are NONE)."""

    NONE = 0
    STRAIGHT = 1
    LEFT = 2
    RIGHT = 3
    UTURN = 4


class LaneType(IntEnum):
    """What may drive on a lane; vehicles route on VEHICLE and BUS lanes."""

    VEHICLE = 0
    BUS = 1
    BIKE = 2


#: The 14 regular nuPlan scenario types (pdm_nuplan_facts.md C.1), in the order of the paper's tables.
NUPLAN_TYPES: tuple[str, ...] = (
    "starting_left_turn",
    "starting_right_turn",
    "starting_straight_traffic_light_intersection_traversal",
    "stopping_with_lead",
    "high_lateral_acceleration",
    "high_magnitude_speed",
    "low_magnitude_speed",
    "traversing_pickup_dropoff",
    "waiting_for_pedestrian_to_cross",
    "behind_long_vehicle",
    "stationary_in_traffic",
    "near_multiple_vehicles",
    "changing_lane",
    "following_lane_with_lead",
)

#: The 8 interPlan long-tail types, in the order of the paper's Table 1.
LONG_TAIL_TYPES: tuple[str, ...] = (
    "construction_zone",
    "accident_zone",
    "jaywalker",
    "nudge",
    "overtake",
    "low_traffic_density",
    "medium_traffic_density",
    "high_traffic_density",
)

#: Long-tail types whose interPlan score gates on passing the obstacles ("ego sorts ...").
OBSTACLE_TYPES = frozenset({"construction_zone", "accident_zone", "jaywalker", "nudge", "overtake"})
#: Long-tail types that test a lane change towards a goal lane.
DENSITY_TYPES = frozenset({"low_traffic_density", "medium_traffic_density", "high_traffic_density"})

TOWNS: tuple[str, ...] = ("boston", "pittsburgh", "las_vegas", "singapore")


class SahError(Exception):
    """An error caused by user input (a file, a config value, a flag): printed as one line, exit 2."""


def config_int(value, key: str, minimum: int | None = None) -> int:
    """An integer config value (``max_steps=abc`` or ``seed=2.5`` get a one-line error naming the key)."""
    if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
        raise SahError(f"{key} must be an integer, got {value}")
    try:
        out = int(value)
    except (TypeError, ValueError):
        raise SahError(f"{key} must be an integer, got {value}") from None
    if minimum is not None and out < minimum:
        raise SahError(f"{key} must be >= {minimum}, got {value}")
    return out
