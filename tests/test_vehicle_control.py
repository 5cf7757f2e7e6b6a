import numpy as np
import pytest

from sah_cli.sim.controllers import (
    CommandReplayController,
    TwoStageController,
    build_controller,
    resample_poses,
)
from sah_cli.sim.lqr import (
    DEFAULT_LQR,
    fit_curvature_profile,
    fit_velocity_profile,
    lqr_command,
    simulate_proposals,
    simulate_proposals_with_commands,
    track,
)
from sah_cli.sim.types import PACIFICA, Trajectory
from sah_cli.sim.vehicle import KinematicBicycle
from sah_cli.types import EGO_STATE_DIM, SahError
from sah_cli.types import StateIdx as S

L = PACIFICA.wheel_base
DT = 0.1


def _state(x=0.0, y=0.0, yaw=0.0, v=0.0, steer=0.0, accel=0.0):
    s = np.zeros(EGO_STATE_DIM)
    s[S.X], s[S.Y], s[S.YAW], s[S.VX], s[S.STEER], s[S.AX] = x, y, yaw, v, steer, accel
    s[S.YAW_RATE] = v * np.tan(steer) / L
    return s


def _straight(x0, v, k, y=0.0):
    """``[K, 3]`` poses along the x axis at constant speed."""
    return np.stack([x0 + v * DT * np.arange(k), np.full(k, y), np.zeros(k)], axis=1)


def _circle_point(phi, radius):
    """Counter-clockwise circle through the origin (heading 0 there), centre (0, radius)."""
    return np.stack([radius * np.sin(phi), radius - radius * np.cos(phi), phi], axis=-1)


# ---------------------------------------------------------------------------------------- bicycle


def test_bicycle_straight_line_closed_form():
    model = KinematicBicycle()
    out = model.rollout(_state(yaw=0.3, v=5.0)[None], np.zeros((1, 30, 2)), DT)[0]
    t = DT * np.arange(31)
    assert np.allclose(out[:, S.X], 5.0 * t * np.cos(0.3)) and np.allclose(out[:, S.Y], 5.0 * t * np.sin(0.3))
    assert np.allclose(out[:, S.YAW], 0.3) and np.allclose(out[:, S.VX], 5.0)
    assert np.allclose(out[1:, [S.VY, S.AX, S.AY, S.STEER, S.YAW_RATE, S.YAW_ACC]], 0.0)


def test_bicycle_constant_steering_circle():
    model, v = KinematicBicycle(), 6.0
    cmd = np.zeros((1, 203, 2))
    cmd[0, :3, 1] = 0.3  # steer for 3 steps, then hold (the lag leaves no residual motion)
    out = model.rollout(_state(v=v)[None], cmd, DT)[0]
    delta = 3 * DT * 0.3 * DT / (DT + model.steering_time_constant)
    assert np.allclose(out[3:, S.STEER], delta, atol=1e-15)
    assert np.allclose(out[3:, S.YAW_RATE], v * np.tan(delta) / L)
    # Euler vertices with equal steps and turns lie on one circle: radius v dt / (2 sin(dpsi / 2)).
    pts = out[4:, :2]
    a, b, c = pts[0], pts[60], pts[120]
    mat = 2 * np.array([b - a, c - a])
    centre = np.linalg.solve(mat, [b @ b - a @ a, c @ c - a @ a])
    radius = np.hypot(*(pts - centre).T)
    dpsi = DT * v * np.tan(delta) / L
    assert np.allclose(radius, v * DT / (2 * np.sin(dpsi / 2)), rtol=1e-9)
    assert np.allclose(radius, L / np.tan(delta), rtol=1e-3)


def test_bicycle_command_lag_one_step():
    model = KinematicBicycle()
    s = _state(v=3.0, steer=0.1)
    out = model.propagate(s[None], np.array([[2.0, 0.5]]), DT)[0]
    assert out[S.AX] == pytest.approx(2.0 * DT / (DT + 0.2))  # 0.667
    assert out[S.VX] == pytest.approx(3.0 + DT * 2.0 / 3.0)
    assert out[S.STEER_RATE] == pytest.approx(0.5 * DT / (DT + 0.05))  # 0.333
    assert out[S.STEER] == pytest.approx(0.1 + DT * 0.5 / 1.5)
    assert out[S.YAW] == pytest.approx(DT * 3.0 * np.tan(0.1) / L)  # pose uses the old speed/steering
    assert out[S.YAW_RATE] == pytest.approx(out[S.VX] * np.tan(out[S.STEER]) / L)
    assert out[S.YAW_ACC] == pytest.approx((out[S.YAW_RATE] - s[S.YAW_RATE]) / DT)


def test_bicycle_steering_clip_and_heading_wrap():
    model = KinematicBicycle()
    out = model.propagate(np.stack([_state(v=1.0, steer=1.0), _state(v=1.0, steer=-1.0)]),
                          np.array([[0.0, 10.0], [0.0, -10.0]]), DT)
    assert np.allclose(out[:, S.STEER], [np.pi / 3, -np.pi / 3])
    s = _state(yaw=np.pi - 0.01, v=10.0, steer=0.2)
    yaw = model.propagate(s[None], np.zeros((1, 2)), DT)[0, S.YAW]
    assert -np.pi <= yaw < np.pi
    assert yaw == pytest.approx(np.pi - 0.01 + DT * 10.0 * np.tan(0.2) / L - 2 * np.pi)


# ---------------------------------------------------------------------------------------- LQR


def test_lqr_converges_from_lateral_offset():
    states = simulate_proposals(_state(y=0.5, v=5.0), _straight(0.0, 5.0, 101)[None], DT)[0]
    err = np.abs(states[:, S.Y])
    assert err.max() <= 0.5 + 1e-9 and err[50:].max() < 0.1  # after 5 s: within 0.1 m, and stays there
    approach = err[: np.argmax(err < 0.05) + 1]
    assert np.all(np.diff(approach) <= 0.0)  # shrinks monotonically until within 5 cm


def test_lqr_keeps_constant_speed():
    start = _state(y=0.3, yaw=0.05, v=8.0)
    states = simulate_proposals(start, _straight(0.0, 8.0, 41)[None], DT)[0]
    assert np.abs(states[:, S.VX] - 8.0).max() < 0.1


def test_lqr_stopping_mode():
    ref = _straight(0.0, 0.1, 21)[None]
    cmd = track(_state(yaw=0.1, v=0.15)[None], ref, DT)[0]
    assert cmd[0] == pytest.approx(-0.5 * (0.15 - 0.1)) and cmd[1] == 0.0
    cmd = track(_state(yaw=0.1, v=0.3)[None], ref, DT)[0]  # above the stopping speed: LQR
    assert cmd[0] == pytest.approx(10.0 / 11.0 * (0.1 - 0.3)) and cmd[1] != 0.0


def test_velocity_fit_recovers_constant_acceleration():
    k, v0, a = 41, 3.0, 0.8
    v = v0 + a * DT * np.arange(k - 1)
    heading = 0.2 + 0.01 * np.arange(k)
    step = DT * v[:, None] * np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], axis=1)
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    poses = np.concatenate([xy, heading[:, None]], axis=1)
    vel, acc = fit_velocity_profile(poses[None], DT)
    assert np.allclose(vel[0], v, atol=1e-9) and np.allclose(acc[0], a, atol=1e-8)


def test_curvature_fit_recovers_constant_arc():
    radius, v, k = 30.0, 8.0, 41
    poses = _circle_point(v * DT / radius * np.arange(k), radius)
    kappa, rate = fit_curvature_profile(poses[None], np.full((1, k - 1), v), DT)
    assert np.allclose(kappa, 1.0 / radius, atol=1e-9) and np.allclose(rate, 0.0, atol=1e-7)
    vel, _ = fit_velocity_profile(poses[None], DT)  # chord projection: slightly below v
    kappa, _ = fit_curvature_profile(poses[None], vel, DT)
    assert np.allclose(kappa, 1.0 / radius, rtol=1e-3)


def test_curvature_fit_of_one_profile_equals_the_batched_sweep():
    """The tracker's single profile is swept on Python floats, a batch on numpy rows: the same
    operations, so bit for bit the same curvatures."""
    rng = np.random.default_rng(3)
    for k in (2, 3, 17, 81):
        yaw = np.cumsum(rng.normal(0.0, 0.02, (4, k)), axis=1)
        step = rng.uniform(0.0, 1.5, (4, 1))
        poses = np.stack([np.cumsum(step * np.cos(yaw), axis=1), np.cumsum(step * np.sin(yaw), axis=1), yaw], -1)
        vel = rng.uniform(0.0, 15.0, (4, k - 1))
        kappa, rate = fit_curvature_profile(poses, vel, DT)
        for b in range(4):
            one, one_rate = fit_curvature_profile(poses[b:b + 1], vel[b:b + 1], DT)
            assert np.array_equal(one[0], kappa[b]) and np.array_equal(one_rate[0], rate[b])


def test_fits_match_dense_regularised_least_squares():
    """The precomputed / tridiagonal solves equal the textbook problem of A.8 in its own variables."""
    rng = np.random.default_rng(1)
    k, p = 41, DEFAULT_LQR
    m = k - 1
    heading = np.cumsum(rng.normal(0.0, 0.02, k))
    step = DT * rng.uniform(0.0, 12.0, m)[:, None] * np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], 1)
    xy = np.concatenate([np.zeros((1, 2)), np.cumsum(step + rng.normal(0, 0.05, (m, 2)), axis=0)])
    poses = np.concatenate([xy, heading[:, None]], axis=1)
    tmat = np.tril(np.full((m, m), DT))
    tmat[:, 0] = 1.0  # profile = T @ [initial value, rates]
    # velocity: rows dt (cos, sin)(heading_k) T_k, jerk rows sqrt(p) (a_{j+1} - a_j)
    design = (DT * np.stack([np.cos(heading[:-1]), np.sin(heading[:-1])], 1)[:, :, None] * tmat[:, None, :])
    jerk = np.zeros((m - 2, m))
    jerk[np.arange(m - 2), np.arange(1, m - 1)], jerk[np.arange(m - 2), np.arange(2, m)] = -1.0, 1.0
    a_full = np.concatenate([design.reshape(2 * m, m), np.sqrt(p.jerk_penalty) * jerk])
    y_full = np.concatenate([np.diff(xy, axis=0).reshape(-1), np.zeros(m - 2)])
    x_vel = np.linalg.lstsq(a_full, y_full, rcond=None)[0]
    vel, acc = fit_velocity_profile(poses, DT)
    assert np.allclose(vel, tmat @ x_vel, atol=1e-8) and np.allclose(acc, x_vel[1:], atol=1e-6)
    # curvature: rows dt v_k T_k, penalty rows sqrt(diag(p0, pr, ..))
    reg = np.sqrt(np.r_[p.initial_curvature_penalty, np.full(m - 1, p.curvature_rate_penalty)])
    a_full = np.concatenate([DT * vel[:, None] * tmat, np.diag(reg)])
    y_full = np.concatenate([np.angle(np.exp(1j * np.diff(heading))), np.zeros(m)])
    x_curv = np.linalg.lstsq(a_full, y_full, rcond=None)[0]
    kappa, rate = fit_curvature_profile(poses, vel, DT)
    assert np.allclose(kappa, tmat @ x_curv, atol=1e-8) and np.allclose(rate, x_curv[1:], atol=1e-6)


def test_lateral_law_matches_explicit_matrix_products():
    rng = np.random.default_rng(3)
    n, n_h, p = 5, DEFAULT_LQR.horizon, DEFAULT_LQR
    states = np.stack([_state(x=rng.normal(), y=rng.normal(), yaw=rng.normal() * 0.3, v=rng.uniform(1, 10),
                              steer=rng.normal() * 0.1) for _ in range(n)])
    ref_pose = rng.normal(size=(n, 3)) * [1.0, 1.0, 0.3]
    v_ref = rng.uniform(1, 10, n)
    kappa = rng.normal(size=(n, n_h)) * 0.05
    cmd = lqr_command(states, ref_pose, v_ref, kappa, DT, p)
    q = np.diag(p.q_lateral)
    for i in range(n):
        accel = 10.0 / 11.0 * (v_ref[i] - states[i, S.VX])
        assert cmd[i, 0] == pytest.approx(accel)
        dx, dy = states[i, :2] - ref_pose[i, :2]
        c, s = np.cos(ref_pose[i, 2]), np.sin(ref_pose[i, 2])
        x0 = np.array([-dx * s + dy * c, np.angle(np.exp(1j * (states[i, S.YAW] - ref_pose[i, 2]))),
                       states[i, S.STEER]])
        a_tot, b_tot, g_tot = np.eye(3), np.zeros(3), np.zeros(3)
        for j in range(n_h):
            vj = states[i, S.VX] + accel * DT * j
            a_j = np.array([[1, vj * DT, 0], [0, 1, vj * DT / L], [0, 0, 1]])
            a_tot, b_tot = a_j @ a_tot, a_j @ b_tot + [0, 0, DT]
            g_tot = a_j @ g_tot + [0, -vj * kappa[i, j] * DT, 0]
        free = a_tot @ x0 + g_tot
        free[1:] = np.angle(np.exp(1j * free[1:]))
        u = -(b_tot @ q @ free) / (b_tot @ q @ b_tot + p.r_lateral)
        assert cmd[i, 1] == pytest.approx(u, rel=1e-9, abs=1e-12)


def test_simulate_proposals_batched_equals_loop():
    rng = np.random.default_rng(0)
    props = np.stack([_circle_point(rng.uniform(2, 10) * DT / r * np.arange(41), r)
                      for r in rng.choice([-25.0, 40.0, 1e4, 60.0], 6)])
    props[:, :, 1] += rng.normal(size=(6, 1))
    start = _state(v=4.0, steer=0.05, accel=0.3)
    states, cmds = simulate_proposals_with_commands(start, props, DT)
    assert states.shape == (6, 41, EGO_STATE_DIM) and cmds.shape == (6, 40, 2)
    assert np.allclose(states[:, 0], start)
    for i in range(6):
        s_i, c_i = simulate_proposals_with_commands(start, props[i: i + 1], DT)
        assert np.allclose(s_i[0], states[i], atol=1e-12) and np.allclose(c_i[0], cmds[i], atol=1e-12)
    replay = KinematicBicycle().rollout(np.tile(start, (6, 1)), cmds, DT)
    assert np.allclose(replay, states, atol=1e-12)  # the stored commands reproduce the rollout


# ---------------------------------------------------------------------------------------- controllers


@pytest.mark.parametrize("traj_dt", [0.1, 0.5])
def test_two_stage_follows_circle(traj_dt):
    radius, v = 30.0, 8.0
    ctrl = build_controller("two_stage")
    assert isinstance(ctrl, TwoStageController)
    state = _state(v=v, steer=np.arctan(L / radius))
    ctrl.reset(state)
    worst = 0.0
    for _ in range(100):
        phi = np.arctan2(state[S.X], radius - state[S.Y])  # arc angle of the ego's projection
        n = int(round(8.0 / traj_dt)) + 1
        traj = Trajectory(_circle_point(phi + v * traj_dt / radius * np.arange(n), radius), dt=traj_dt)
        state = ctrl.step(state, traj, DT)
        worst = max(worst, abs(np.hypot(state[S.X], state[S.Y] - radius) - radius))
    assert worst < 0.3 and abs(state[S.VX] - v) < 0.1


def test_resample_poses_keeps_time_zero_and_horizon():
    poses = _straight(0.0, 5.0, 21)
    out = resample_poses(poses[::5], 0.5, 0.1)
    assert out.shape == (21, 3) and np.allclose(out, poses)
    assert resample_poses(poses, 0.1, 0.3).shape == (7, 3)  # 2.0 s horizon -> samples at 0, 0.3, .., 1.8 s


def test_command_replay():
    ctrl = build_controller("command_replay")
    assert isinstance(ctrl, CommandReplayController)
    start = _state(v=5.0)
    ctrl.reset(start)
    with pytest.raises(ValueError, match="no commands"):
        ctrl.step(start, Trajectory(_straight(0.0, 5.0, 5)), DT)
    cmds = np.array([[1.0, 0.1], [-1.0, -0.2], [0.0, 0.0], [0.0, 0.0]])
    traj = Trajectory(_straight(0.0, 5.0, 5), commands=cmds)
    model = KinematicBicycle()
    nxt = ctrl.step(start, traj, DT)
    assert np.allclose(nxt, model.propagate(start[None], cmds[:1], DT)[0])
    again = ctrl.step(nxt, traj, DT)  # same trajectory object: the next stored command
    assert np.allclose(again, model.propagate(nxt[None], cmds[1:2], DT)[0])


def test_build_controller_unknown_name():
    with pytest.raises(SahError, match="valid controllers: two_stage, command_replay"):
        build_controller("ilqr")
