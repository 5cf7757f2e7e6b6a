"""Ego motion model: a batched kinematic bicycle (rear-axle reference) with first-order command lags.

Re-implements the behaviour of nuPlan's ``KinematicBicycleModel`` and PDM's batched copy
(pdm_nuplan_facts.md A.9): commands are (longitudinal acceleration [m/s^2], steering rate [rad/s]);
each passes through a first-order lag, then the state is integrated with one forward-Euler step.
There are no acceleration or steering-rate limits; only the steering angle is clipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from sah_cli.geometry import frozen_scalars
from sah_cli.sim.types import PACIFICA, VehicleParameters
from sah_cli.types import EGO_STATE_DIM, StateIdx

S = StateIdx
_TWO_PI = 2.0 * np.pi


@lru_cache(maxsize=64)
def _step_constants(model: KinematicBicycle, dt: float) -> tuple[np.ndarray, ...]:
    """The scalar factors of :meth:`KinematicBicycle.step_columns` as
    :func:`~sah_cli.geometry.frozen_scalars` (on a PDM call's 15 columns the scalar overhead was
    most of a step's cost)."""
    return frozen_scalars(dt / (dt + model.accel_time_constant), dt / (dt + model.steering_time_constant), dt,
                          np.pi, _TWO_PI, model.wheel_base, -model.max_steering, model.max_steering, 0.0)


@dataclass(frozen=True)
class KinematicBicycle:
    """Kinematic bicycle with lagged acceleration and steering (nuPlan's constants by default).

    Attributes:
        wheel_base: rear axle -> front axle [m].
        max_steering: steering angle clip [rad] (pi/3).
        accel_time_constant: first-order lag of the acceleration [s].
        steering_time_constant: first-order lag of the steering angle [s].
    """

    wheel_base: float = PACIFICA.wheel_base
    max_steering: float = np.pi / 3.0
    accel_time_constant: float = 0.2
    steering_time_constant: float = 0.05

    @staticmethod
    def from_vehicle(params: VehicleParameters = PACIFICA) -> KinematicBicycle:
        return KinematicBicycle(wheel_base=params.wheel_base)

    def propagate(self, states: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
        """One step of the model.

        Args:
            states: ``[N, S]`` ego states (rear axle, :class:`StateIdx` columns).
            commands: ``[N, 2]`` commanded (acceleration [m/s^2], steering rate [rad/s]).
            dt: step [s].
        Returns:
            ``[N, S]`` next states. ``AX`` and ``STEER_RATE`` hold the lagged (applied) commands,
            ``VY`` and ``AY`` are 0, ``YAW_RATE = v tan(delta) / L`` at the new state and
            ``YAW_ACC`` is its finite difference over the step.
        """
        states = np.asarray(states, dtype=np.float64)
        commands = np.asarray(commands, dtype=np.float64)
        out = np.empty((EGO_STATE_DIM, len(states)))
        self.step_columns(states.T, commands[:, 0], commands[:, 1], dt, out)
        return out.T.copy()

    def step_columns(self, cur: np.ndarray, accel_cmd: np.ndarray, steer_rate_cmd: np.ndarray, dt: float,
                     out: np.ndarray) -> None:
        """:meth:`propagate` on column-major states (``[S, N]`` in, written into ``out [S, N]``).

        The kernel behind :meth:`propagate`, laid out so a closed-loop rollout can keep its states
        as contiguous rows without transposing at every step.
        """
        k_accel, k_steer, c_dt, c_pi, c_2pi, c_wb, c_lo, c_hi, c_zero = _step_constants(self, dt)
        v, yaw, steer = cur[S.VX], cur[S.YAW], cur[S.STEER]
        # 1. first-order lags: new = old + dt / (dt + tau) * (ideal - old), ideal steering = old + dt * rate,
        #    so the applied steering rate is dt / (dt + tau) * commanded rate.
        accel = cur[S.AX] + k_accel * (accel_cmd - cur[S.AX])
        steer_rate = k_steer * steer_rate_cmd
        # 2. forward Euler: the pose uses the current speed and steering, v and delta the lagged commands
        v_dt = c_dt * v
        out[S.X] = cur[S.X] + v_dt * np.cos(yaw)
        out[S.Y] = cur[S.Y] + v_dt * np.sin(yaw)
        out[S.YAW] = np.remainder(yaw + v_dt * np.tan(steer) / c_wb + c_pi, c_2pi) - c_pi
        out[S.VX] = v + c_dt * accel
        out[S.VY] = c_zero
        out[S.AX] = accel
        out[S.AY] = c_zero
        out[S.STEER] = np.minimum(np.maximum(steer + c_dt * steer_rate, c_lo), c_hi)
        out[S.STEER_RATE] = steer_rate
        out[S.YAW_RATE] = out[S.VX] * np.tan(out[S.STEER]) / c_wb
        out[S.YAW_ACC] = (out[S.YAW_RATE] - cur[S.YAW_RATE]) / c_dt

    def rollout(self, initial: np.ndarray, commands: np.ndarray, dt: float) -> np.ndarray:
        """Apply a command sequence open-loop.

        Args:
            initial: ``[N, S]`` start states.
            commands: ``[N, T, 2]`` (acceleration, steering rate) per step.
            dt: step [s].
        Returns:
            ``[N, T + 1, S]``; row 0 is ``initial``.
        """
        initial = np.asarray(initial, dtype=np.float64).reshape(-1, EGO_STATE_DIM)
        commands = np.asarray(commands, dtype=np.float64)
        n, t = commands.shape[:2]
        # Shape: (T + 1, S, N) column-major buffer, transposed once at the end.
        buf = np.empty((t + 1, EGO_STATE_DIM, n))
        buf[0] = initial.T
        cmd = np.ascontiguousarray(commands.transpose(1, 2, 0))
        for k in range(t):
            self.step_columns(buf[k], cmd[k, 0], cmd[k, 1], dt, buf[k + 1])
        return np.ascontiguousarray(buf.transpose(2, 0, 1))
