"""PDM stage 7: the emergency brake (pdm_nuplan_facts.md A.12).

PDM brakes when the best proposal has an at-fault collision within ``max_time_to_collision``
(2 s) and the ego is not faster than ``max_ego_speed`` (5 m/s). The brake trajectory is a straight
line ahead of the ego at a constant "correcting velocity" derived from a proportional brake
command (PDM's formula, units mixed as in the original: an acceleration is added to a speed).
"""

from __future__ import annotations

import numpy as np

from sah_cli.planners.pdm.config import DEFAULT_BRAKE, BrakeConfig
from sah_cli.sim.types import PACIFICA, VehicleParameters
from sah_cli.types import EGO_STATE_DIM, StateIdx

S = StateIdx


def needs_emergency_brake(time_to_collision: float, ego_speed: float, cfg: BrakeConfig = DEFAULT_BRAKE) -> bool:
    """Whether to brake: at-fault collision in <= ``max_time_to_collision`` s at <= ``max_ego_speed`` m/s."""
    return bool(cfg.enabled and time_to_collision <= cfg.max_time_to_collision and ego_speed <= cfg.max_ego_speed)


def correcting_velocity(ego_state: np.ndarray, cfg: BrakeConfig = DEFAULT_BRAKE,
                        params: VehicleParameters = PACIFICA) -> float:
    """The brake trajectory's constant speed [m/s] (negative values drive the line backwards).

    Moving (centre longitudinal speed ``v > moving_speed``): ``u = clip(-gain v)``, speed
    ``factor (v + u)``. Otherwise: ``u = p (0 - v) + d (-a)`` with the centre acceleration ``a``,
    speed ``clip(u)``.
    """
    v = float(ego_state[S.VX])  # the centre's longitudinal speed equals the rear axle's
    if v > cfg.moving_speed:
        u = float(np.clip(-cfg.moving_gain * v, cfg.min_accel, cfg.max_accel))
        return cfg.velocity_factor * (v + u)
    d = params.rear_axle_to_center
    a_centre = float(ego_state[S.AX] + d * (ego_state[S.YAW_RATE] ** 2 + ego_state[S.YAW_ACC]))
    u = cfg.stop_p_gain * (0.0 - v) + cfg.stop_d_gain * (-a_centre)
    return float(np.clip(u, cfg.min_accel, cfg.max_accel))


def brake_trajectory(ego_state: np.ndarray, num_steps: int, dt: float, cfg: BrakeConfig = DEFAULT_BRAKE,
                     params: VehicleParameters = PACIFICA) -> np.ndarray:
    """``[num_steps + 1, S]`` rear-axle states on the ego's heading at the correcting velocity
    (velocities, accelerations and steering zero, as PDM's output)."""
    speed = correcting_velocity(ego_state, cfg, params)
    t = np.arange(num_steps + 1) * dt
    out = np.zeros((num_steps + 1, EGO_STATE_DIM))
    yaw = float(ego_state[S.YAW])
    out[:, S.X] = ego_state[S.X] + speed * t * np.cos(yaw)
    out[:, S.Y] = ego_state[S.Y] + speed * t * np.sin(yaw)
    out[:, S.YAW] = yaw
    return out
