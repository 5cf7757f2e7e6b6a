"""Ego controllers: turn the planner's trajectory into the next simulated ego state.

``two_stage`` is nuPlan's default (LQR tracker + kinematic bicycle, pdm_nuplan_facts.md B.5);
``command_replay`` is what SAH-Drive's scripts use (nuPlan's ``one_stage_controller``, which pops
the (acceleration, steering rate) commands stored in the trajectory and feeds them to the same
bicycle, without tracking; sah_drive_facts.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from sah_cli.sim.lqr import DEFAULT_LQR, LQRParameters, track
from sah_cli.sim.types import Trajectory
from sah_cli.sim.vehicle import KinematicBicycle
from sah_cli.types import EGO_STATE_DIM, SahError


class Controller(Protocol):
    """Moves the ego one simulation step along (or by) the planner's latest trajectory."""

    name: str

    def reset(self, initial_state: np.ndarray) -> None: ...

    def step(self, state: np.ndarray, trajectory: Trajectory, dt: float) -> np.ndarray:
        """``[S]`` current state, the trajectory returned at this step, step [s] -> ``[S]`` next state."""
        ...


def resample_poses(poses: np.ndarray, dt_in: float, dt_out: float) -> np.ndarray:
    """Poses ``[K, 3]`` at spacing ``dt_in`` -> ``[K', 3]`` at ``dt_out`` over the same horizon.

    Positions are interpolated linearly and the heading along its unwrapped sequence (row 0 stays
    at time 0; the last sample is the last multiple of ``dt_out`` within the horizon).
    """
    poses = np.asarray(poses, dtype=np.float64)
    if abs(dt_in - dt_out) < 1e-12:
        return poses.copy()
    t_in = np.arange(len(poses)) * dt_in
    t_out = np.arange(int(np.floor(t_in[-1] / dt_out + 1e-9)) + 1) * dt_out
    yaw = np.unwrap(poses[:, 2])
    out = np.stack([np.interp(t_out, t_in, poses[:, 0]), np.interp(t_out, t_in, poses[:, 1]),
                    np.interp(t_out, t_in, yaw)], axis=1)
    out[:, 2] = np.remainder(out[:, 2] + np.pi, 2.0 * np.pi) - np.pi
    return out


@dataclass
class TwoStageController:
    """LQR tracking of the trajectory (resampled at ``params.dt``, row 0 = now), then the bicycle.

    As nuPlan's ``TwoStageController``: the reference speed is the fitted speed ``horizon`` steps
    ahead and the reference curvatures the next ``horizon`` fitted ones, both from the poses only.

    nuPlan's trajectories are indexed by time: when the planner hands back the same trajectory
    object again (no replan, as SAH-Drive between its 2 Hz replans), it is tracked from the time
    elapsed since it was first returned, not from its first row.
    """

    params: LQRParameters = DEFAULT_LQR
    model: KinematicBicycle = field(default_factory=KinematicBicycle)
    name: str = "two_stage"
    _trajectory: Trajectory | None = field(default=None, init=False, repr=False)
    _elapsed: float = field(default=0.0, init=False, repr=False)

    def reset(self, initial_state: np.ndarray) -> None:
        self._trajectory, self._elapsed = None, 0.0

    def step(self, state: np.ndarray, trajectory: Trajectory, dt: float) -> np.ndarray:
        state = np.asarray(state, dtype=np.float64).reshape(1, EGO_STATE_DIM)
        if trajectory is self._trajectory:
            self._elapsed += dt
        else:
            self._trajectory, self._elapsed = trajectory, 0.0
        poses = resample_poses(trajectory.states[:, :3], trajectory.dt, self.params.dt)
        if self._elapsed > 0.0:
            skip = int(round(self._elapsed / self.params.dt))
            if skip >= len(poses) - 1:
                raise ValueError(f"two_stage controller: trajectory reused for {self._elapsed:.1f} s but it spans "
                                 f"only {trajectory.horizon_s:.1f} s")
            poses = poses[skip:]
        if len(poses) < 2:
            raise ValueError(f"two_stage controller: the trajectory spans {trajectory.horizon_s:.3f} s, "
                             f"less than one tracker step ({self.params.dt} s)")
        command = track(state, poses[None], self.params.dt, self.params)
        return self.model.propagate(state, command, dt)[0]


@dataclass
class CommandReplayController:
    """Applies the trajectory's stored commands open-loop to the bicycle (SAH's one-stage controller).

    A new trajectory object starts at ``commands[0]``; when the planner hands back the same object
    again (no replan), the next stored command is used, as nuPlan's per-trajectory command counter.
    """

    model: KinematicBicycle = field(default_factory=KinematicBicycle)
    name: str = "command_replay"
    _trajectory: Trajectory | None = field(default=None, init=False, repr=False)
    _index: int = field(default=0, init=False, repr=False)

    def reset(self, initial_state: np.ndarray) -> None:
        self._trajectory, self._index = None, 0

    def step(self, state: np.ndarray, trajectory: Trajectory, dt: float) -> np.ndarray:
        if trajectory.commands is None:
            raise ValueError("command_replay controller: the planner's trajectory has no commands "
                             "(Trajectory.commands is None); use the two_stage controller for this planner")
        if trajectory is self._trajectory:
            self._index += 1
        else:
            self._trajectory, self._index = trajectory, 0
        if self._index >= len(trajectory.commands):
            raise ValueError(f"command_replay controller: trajectory reused for {self._index + 1} steps but it "
                             f"holds only {len(trajectory.commands)} commands")
        state = np.asarray(state, dtype=np.float64).reshape(1, EGO_STATE_DIM)
        return self.model.propagate(state, trajectory.commands[self._index][None], dt)[0]


CONTROLLERS = {"two_stage": TwoStageController, "command_replay": CommandReplayController}


def build_controller(name: str) -> Controller:
    """A fresh controller by config name (``two_stage`` or ``command_replay``)."""
    try:
        return CONTROLLERS[name]()
    except KeyError:
        raise SahError(f"unknown controller '{name}'; valid controllers: {', '.join(CONTROLLERS)}") from None
