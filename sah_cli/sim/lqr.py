"""Ego trajectory tracking: nuPlan's LQR tracker, batched over trajectories, and PDM's closed-loop
proposal simulator (LQR + kinematic bicycle) built on it.

Re-implements the maths of nuPlan's ``LQRTracker`` and PDM's ``BatchLQRTracker`` /
``PDMSimulator`` (pdm_nuplan_facts.md A.8, A.9):

1. From the reference poses (spacing ``dt``), fit by regularised least squares an initial velocity
   and an acceleration sequence (jerk penalised), then an initial curvature and a curvature-rate
   sequence (curvature-rate penalised).
2. At time index ``k``: reference velocity = fitted velocity ``horizon`` steps ahead (clamped at the
   end), reference curvatures = the next ``horizon`` fitted curvatures (padded with the last one).
3. Longitudinal: one-step LQR on ``v_N = v_0 + N dt u``. Lateral: one constant steering-rate input
   minimising the terminal cost of the linearised error model over the horizon.
4. Stopping mode when both reference and current speed are <= ``stopping_velocity``.

Commands are not clipped (nuPlan does not clip them either).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from sah_cli.geometry import frozen_scalars, wrap_angle
from sah_cli.sim.types import PACIFICA
from sah_cli.sim.vehicle import KinematicBicycle
from sah_cli.types import EGO_STATE_DIM, StateIdx

S = StateIdx
_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class LQRParameters:
    """Constants of the LQR tracker (nuPlan ``lqr_tracker.yaml``, PDM ``BatchLQRTracker``)."""

    q_longitudinal: float = 10.0  # weight on the terminal speed error [1/(m/s)^2]
    r_longitudinal: float = 1.0  # weight on the acceleration
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error [m], heading [rad], steering [rad]
    r_lateral: float = 1.0  # weight on the steering rate
    horizon: int = 10  # tracking horizon [steps] (1 s lookahead at dt = 0.1 s)
    dt: float = 0.1  # discretisation of the reference and of the error model [s]
    jerk_penalty: float = 1e-4  # velocity fit: penalty on consecutive acceleration differences
    curvature_rate_penalty: float = 1e-2  # curvature fit: penalty on curvature rates
    initial_curvature_penalty: float = 1e-10  # curvature fit: penalty on the initial curvature
    stopping_gain: float = 0.5  # proportional speed gain in stopping mode [1/s]
    stopping_velocity: float = 0.2  # stopping mode below this reference and current speed [m/s]
    wheel_base: float = PACIFICA.wheel_base  # [m]

    def __post_init__(self) -> None:
        if self.horizon < 1 or self.dt <= 0 or self.wheel_base <= 0:
            raise ValueError(f"LQRParameters: need horizon >= 1, dt > 0, wheel_base > 0, got {self}")
        q = tuple(float(x) for x in self.q_lateral)
        if len(q) != 3:
            raise ValueError(f"LQRParameters: q_lateral needs 3 weights, got {self.q_lateral}")
        object.__setattr__(self, "q_lateral", q)


DEFAULT_LQR = LQRParameters()


# --------------------------------------------------------------------------------------------------
# Reference profiles: regularised least-squares fits (velocity: one matrix per size; curvature: a sweep)
# --------------------------------------------------------------------------------------------------


@lru_cache(maxsize=64)
def _integration_matrix(m: int, dt: float) -> np.ndarray:
    """``[M, M]`` T with ``profile = T @ [initial, rates...]``: ``T[k, 0] = 1``, ``T[k, 1:1+k] = dt``."""
    t = np.tril(np.full((m, m), dt))
    t[:, 0] = 1.0
    t.flags.writeable = False
    return t


@lru_cache(maxsize=64)
def _velocity_fit_matrix(m: int, dt: float, jerk_penalty: float) -> np.ndarray:
    """``[M, M]`` W with ``[v0, a_0..a_{M-2}] = W @ p`` for projected displacements ``p [M]``.

    The design matrix rows are ``dt * [cos, sin](heading_k) * T[k]``; since cos^2 + sin^2 = 1 the
    normal matrix ``dt^2 T^T T + jerk R^T R`` does not depend on the poses and is solved once here.
    """
    t = _integration_matrix(m, dt)
    # R: differences of consecutive accelerations, [M - 2, M] (no penalty on v0).
    r = np.zeros((max(m - 2, 0), m))
    idx = np.arange(max(m - 2, 0))
    r[idx, idx + 1], r[idx, idx + 2] = -1.0, 1.0
    normal = dt**2 * t.T @ t + jerk_penalty * r.T @ r
    chol = np.linalg.cholesky(normal)
    w = np.linalg.solve(chol.T, np.linalg.solve(chol, dt * t.T))
    w.flags.writeable = False
    return w


def _along_displacements(poses: np.ndarray) -> np.ndarray:
    """``[..., K-1]`` displacement between consecutive poses projected on the first one's heading."""
    heading = poses[..., :-1, 2]
    return np.diff(poses[..., 0], axis=-1) * np.cos(heading) + np.diff(poses[..., 1], axis=-1) * np.sin(heading)


def fit_velocity_profile(poses: np.ndarray, dt: float, jerk_penalty: float = DEFAULT_LQR.jerk_penalty
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Fit speeds to poses: displacement_k ~ dt v_k (cos, sin)(heading_k), v_k = v_0 + dt sum_{j<k} a_j.

    Minimises the squared displacement residual plus ``jerk_penalty * sum (a_{j+1} - a_j)^2``.

    Args:
        poses: ``[..., K, 3]`` (x, y, yaw) at spacing ``dt`` [s], ``K >= 2``.
    Returns:
        velocity ``[..., K-1]`` [m/s] and acceleration ``[..., K-2]`` [m/s^2].
    """
    poses = np.asarray(poses, dtype=np.float64)
    m = poses.shape[-2] - 1
    if m < 1:
        raise ValueError(f"fit_velocity_profile: need at least 2 poses, got {poses.shape}")
    along = _along_displacements(poses)
    x = along @ _velocity_fit_matrix(m, float(dt), float(jerk_penalty)).T
    return x @ _integration_matrix(m, float(dt)).T, x[..., 1:]


def fit_curvature_profile(poses: np.ndarray, velocity: np.ndarray, dt: float,
                          curvature_rate_penalty: float = DEFAULT_LQR.curvature_rate_penalty,
                          initial_curvature_penalty: float = DEFAULT_LQR.initial_curvature_penalty
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Fit curvatures to heading changes: dheading_k ~ dt v_k kappa_k, kappa_k = kappa_0 + dt sum_{j<k} r_j.

    Minimises the squared residual plus ``initial_curvature_penalty kappa_0^2 +
    curvature_rate_penalty sum r_j^2``. Solved in the curvatures themselves
    (``r_j = (kappa_{j+1} - kappa_j) / dt``, a one-to-one change of variables, so the minimiser is
    the same): the normal matrix is then tridiagonal, ``diag(dt^2 v^2) + p_0 e_0 e_0^T +
    (p_r / dt^2) D^T D``, and one Thomas sweep solves the whole batch.

    Args:
        poses: ``[..., K, 3]`` at spacing ``dt`` [s].
        velocity: ``[..., K-1]`` speeds [m/s] (from :func:`fit_velocity_profile`).
    Returns:
        curvature ``[..., K-1]`` [1/m] and curvature rate ``[..., K-2]`` [1/(m s)].
    """
    poses = np.asarray(poses, dtype=np.float64)
    lead = poses.shape[:-2]
    m = poses.shape[-2] - 1
    dheading = wrap_angle(np.diff(poses[..., 2], axis=-1))
    # Shape: (M, B) rows are time steps, so each sweep step touches contiguous memory.
    v = np.asarray(velocity, dtype=np.float64).reshape(-1, m).T
    rhs = dt * v * dheading.reshape(-1, m).T
    off = -curvature_rate_penalty / dt**2
    diag = dt**2 * v * v
    diag[:-1] -= off
    diag[1:] -= off
    diag[0] += initial_curvature_penalty
    # Thomas algorithm (the matrix is symmetric positive definite and diagonally dominant), on
    # lists of [B] rows to keep the per-step overhead small; for a single profile (the tracker's,
    # every simulation step) on Python floats, the same IEEE operations without numpy's per-call cost
    single = diag.shape[1] == 1
    d, r = (diag[:, 0].tolist(), rhs[:, 0].tolist()) if single else (list(diag), list(rhs))
    inv = 1.0 / d[0]
    c_prime, d_prime = [off * inv], [r[0] * inv]
    for i in range(1, m):
        inv = 1.0 / (d[i] - off * c_prime[-1])
        c_prime.append(off * inv)
        d_prime.append((r[i] - off * d_prime[-1]) * inv)
    back = d_prime[:]  # floats or [B] rows alike
    for i in range(m - 2, -1, -1):
        back[i] = d_prime[i] - c_prime[i] * back[i + 1]
    kappa = np.array(back, dtype=np.float64).reshape(m, -1)
    kappa = kappa.T.reshape(*lead, m)
    return kappa, np.diff(kappa, axis=-1) / dt


def fit_reference_profiles(poses: np.ndarray, dt: float, params: LQRParameters = DEFAULT_LQR
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Velocity ``[..., K-1]`` and curvature ``[..., K-1]`` profiles of reference poses ``[..., K, 3]``."""
    velocity, _ = fit_velocity_profile(poses, dt, params.jerk_penalty)
    curvature, _ = fit_curvature_profile(poses, velocity, dt, params.curvature_rate_penalty,
                                         params.initial_curvature_penalty)
    return velocity, curvature


# --------------------------------------------------------------------------------------------------
# The one-step control law
# --------------------------------------------------------------------------------------------------


@lru_cache(maxsize=16)
def _horizon_constants(n_h: int) -> tuple[np.ndarray, tuple[float, ...]]:
    """Sums over the horizon steps ``i, j in [0, H)`` used by the closed-form lateral law.

    Returns:
        ``[H, 5]`` per-step curvature weights (1, j, #{i>j}, sum_{i>j}(i + j), sum_{i>j} i j) and the
        constants (P1, P2, cB0, cB1, cB2, cC0, cC1, cC2) with ``P1 = sum i``, ``P2 = sum i^2``,
        ``cB = sum_{j<i} (1, i + j, i j)``, ``cC = sum_{j<i} (j, j (i + j), i j^2)``.
    """
    i = np.arange(n_h, dtype=np.float64)
    later = i[None, :] > i[:, None]  # [j, i]: i > j
    ii, jj = np.broadcast_to(i[None, :], later.shape), np.broadcast_to(i[:, None], later.shape)
    w = np.stack([np.ones(n_h), i, later.sum(1), np.where(later, ii + jj, 0).sum(1),
                  np.where(later, ii * jj, 0).sum(1)], axis=1)
    w.flags.writeable = False
    c_b = [w[:, 2].sum(), w[:, 3].sum(), w[:, 4].sum()]
    c_c = [(i * w[:, 2]).sum(), (i * w[:, 3]).sum(), (i * w[:, 4]).sum()]
    return w, tuple(float(x) for x in (i.sum(), (i * i).sum(), *c_b, *c_c))


@lru_cache(maxsize=64)
def _law_constants(n_h: int, dt: float, params: LQRParameters) -> tuple[np.ndarray, ...]:
    """The scalar factors of :func:`_command_columns`, each computed as a Python float in the
    order the law uses it, as :func:`~sah_cli.geometry.frozen_scalars` (on the 15-wide columns of a
    PDM call the scalar overhead was most of the law's cost)."""
    p1, p2, cb0, cb1, cb2, cc0, cc1, cc2 = _horizon_constants(n_h)[1]
    inv_l = 1.0 / params.wheel_base
    gain = n_h * dt
    k_lon = params.q_longitudinal * gain / (params.q_longitudinal * gain * gain + params.r_longitudinal)
    q_e, q_h, q_d = params.q_lateral
    g_d = n_h * dt
    return frozen_scalars(k_lon, dt, np.pi, _TWO_PI, float(n_h), p1, p2, cb0, cb1, cb2, cc0, cc1, cc2,
                          dt * dt * inv_l, dt * dt, inv_l, dt * inv_l, q_e, q_h, q_d * g_d * g_d + params.r_lateral,
                          q_d * g_d, params.stopping_velocity, -params.stopping_gain, 0.0)


def _command_columns(x, y, yaw, v0, steer, ref_x, ref_y, ref_yaw, v_ref, moments, n_h: int, dt: float,
                     params: LQRParameters):
    """The control law on ``[N]`` columns; ``moments [5, N]`` = curvature window @ weights.

    Lateral model over horizon step i (Euler, linearised, speed u_i = v0 + alpha i, alpha = accel dt):

        (1) e_{i+1} = e_i + a_i h_i,  h_{i+1} = h_i + b_i d_i - a_i kappa_i,  d_{i+1} = d_i + dt u,
            a_i = dt u_i, b_i = a_i / L.
        (2) d_i = d_0 + i dt u;  h_i = h_0 + d_0 B_i + u dt C_i - G_i with the exclusive sums
            B_i = sum_{j<i} b_j, C_i = sum_{j<i} j b_j, G_i = sum_{j<i} a_j kappa_j.
        (3) e_H = e_0 + h_0 sum a + d_0 sum a_i B_i + u dt sum a_i C_i - sum a_i G_i.

    Every sum is a quadratic in (v0, alpha) with constant (or curvature-moment) coefficients, so
    the terminal state ``x_free + g u`` costs a few array operations; then
    ``u = -(g^T Q wrap(x_free)) / (g^T Q g + R)``.
    """
    (k_lon, c_dt, c_pi, c_2pi, c_nh, c_p1, c_p2, c_cb0, c_cb1, c_cb2, c_cc0, c_cc1, c_cc2, c_dt2l, c_dt2,
     c_invl, c_dtl, c_qe, c_qh, c_den0, c_qdgd, c_stopv, c_neg_gain, c_zero) = _law_constants(n_h, dt, params)
    # 1. longitudinal: v_H = v0 + (H dt) u, cost q (v_H - v_ref)^2 + r u^2
    accel = k_lon * (v_ref - v0)
    # 2. lateral errors in the reference pose's frame
    dx, dy = x - ref_x, y - ref_y
    c, s = np.cos(ref_yaw), np.sin(ref_yaw)
    e0 = dy * c - dx * s
    h0 = np.remainder(yaw - ref_yaw + c_pi, c_2pi) - c_pi
    # 3. terminal lateral state, eq. (1)-(3)
    alpha = accel * c_dt
    vv, va, aa = v0 * v0, v0 * alpha, alpha * alpha
    sum_a = c_dt * (c_nh * v0 + c_p1 * alpha)
    sum_ab = c_dt2l * (c_cb0 * vv + c_cb1 * va + c_cb2 * aa)
    sum_ac = c_dt2l * (c_cc0 * vv + c_cc1 * va + c_cc2 * aa)
    sum_ag = c_dt2 * (moments[2] * vv + moments[3] * va + moments[4] * aa)
    b_h = sum_a * c_invl
    c_h = c_dtl * (c_p1 * v0 + c_p2 * alpha)
    g_h_total = c_dt * (moments[0] * v0 + moments[1] * alpha)
    e_free = e0 + h0 * sum_a + steer * sum_ab - sum_ag
    h_free = np.remainder(h0 + steer * b_h - g_h_total + c_pi, c_2pi) - c_pi
    g_e, g_h = c_dt * sum_ac, c_dt * c_h
    num = c_qe * g_e * e_free + c_qh * g_h * h_free
    den = c_qe * g_e * g_e + c_qh * g_h * g_h + c_den0
    if params.q_lateral[2]:
        num = num + c_qdgd * (np.remainder(steer + c_pi, c_2pi) - c_pi)
    steer_rate = -num / den
    # 4. stopping mode
    stop = (v_ref <= c_stopv) & (v0 <= c_stopv)
    if np.count_nonzero(stop):  # (ndarray.any costs ~5x more on a 15-wide row)
        accel = np.where(stop, c_neg_gain * (v0 - v_ref), accel)
        steer_rate = np.where(stop, c_zero, steer_rate)
    return accel, steer_rate


def lqr_command(states: np.ndarray, reference_pose: np.ndarray, reference_velocity: np.ndarray,
                reference_curvature: np.ndarray, dt: float, params: LQRParameters = DEFAULT_LQR) -> np.ndarray:
    """The tracker's command for one step, given the reference at the current time.

    Args:
        states: ``[N, S]`` current ego states.
        reference_pose: ``[N, 3]`` reference pose at the current time.
        reference_velocity: ``[N]`` speed to reach ``H`` steps ahead [m/s].
        reference_curvature: ``[N, H]`` curvatures over the horizon [1/m].
        dt: discretisation of the error model [s].
    Returns:
        ``[N, 2]`` (acceleration [m/s^2], steering rate [rad/s]).
    """
    states = np.asarray(states, dtype=np.float64)
    reference_pose = np.asarray(reference_pose, dtype=np.float64)
    reference_curvature = np.asarray(reference_curvature, dtype=np.float64)
    n_h = reference_curvature.shape[1]
    moments = (reference_curvature @ _horizon_constants(n_h)[0]).T
    accel, steer_rate = _command_columns(
        states[:, S.X], states[:, S.Y], states[:, S.YAW], states[:, S.VX], states[:, S.STEER],
        reference_pose[:, 0], reference_pose[:, 1], reference_pose[:, 2],
        np.asarray(reference_velocity, dtype=np.float64), moments, n_h, float(dt), params)
    return np.stack([accel, steer_rate], axis=1)


def _padded_curvature(curvature: np.ndarray, horizon: int) -> np.ndarray:
    """``[N, M + H]`` curvature with the last value repeated, so ``[:, k:k+H]`` is the window at k."""
    return np.concatenate([curvature, np.repeat(curvature[:, -1:], horizon, axis=1)], axis=1)


def track(states: np.ndarray, reference_poses: np.ndarray, dt: float | None = None,
          params: LQRParameters = DEFAULT_LQR) -> np.ndarray:
    """LQR command for one step towards reference poses whose row 0 is the current time.

    Args:
        states: ``[N, S]`` current ego states.
        reference_poses: ``[N, K, 3]`` (x, y, yaw), ``K >= 2``, spacing ``dt``.
        dt: spacing of the poses and discretisation of the tracker [s] (``params.dt`` if None).
    Returns:
        ``[N, 2]`` (acceleration [m/s^2], steering rate [rad/s]).
    """
    dt = params.dt if dt is None else float(dt)
    states = np.asarray(states, dtype=np.float64)
    reference_poses = np.asarray(reference_poses, dtype=np.float64)
    velocity, curvature = fit_reference_profiles(reference_poses, dt, params)
    m = velocity.shape[1]
    v_ref = velocity[:, min(params.horizon, m - 1)]
    kappa = _padded_curvature(curvature, params.horizon)[:, : params.horizon]
    return lqr_command(states, reference_poses[:, 0], v_ref, kappa, dt, params)


# --------------------------------------------------------------------------------------------------
# Closed-loop simulation of proposals (PDM's simulator)
# --------------------------------------------------------------------------------------------------


def simulate_proposals_with_commands(initial_state: np.ndarray, proposals: np.ndarray, dt: float = 0.1,
                                     params: LQRParameters = DEFAULT_LQR,
                                     model: KinematicBicycle | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Track every proposal from the same start state with LQR + bicycle, as PDM's simulator.

    At step ``k`` each proposal's command is computed against that proposal's reference at time
    index ``k`` (profiles fitted once), then the bicycle propagates all proposals together.

    Args:
        initial_state: ``[S]`` current ego state.
        proposals: ``[N, K, 3]`` reference poses at spacing ``dt``, row 0 = now, ``K >= 2``.
        dt: proposal spacing = simulation step = tracker discretisation [s].
        model: motion model (nuPlan's bicycle with ``params.wheel_base`` if None).
    Returns:
        states ``[N, K, S]`` (row 0 = ``initial_state``) and commands ``[N, K-1, 2]``
        (acceleration, steering rate) as computed by the tracker, before the bicycle's lags.
    """
    model = KinematicBicycle(wheel_base=params.wheel_base) if model is None else model
    proposals = np.asarray(proposals, dtype=np.float64)
    n, k_poses = proposals.shape[:2]
    m, n_h, dt = k_poses - 1, params.horizon, float(dt)
    velocity, curvature = fit_reference_profiles(proposals, dt, params)
    # Shape: (M, N) reference speed H steps ahead (clamped at the last fitted speed).
    v_ref = np.ascontiguousarray(velocity[:, np.minimum(np.arange(m) + n_h, m - 1)].T)
    # Shape: (M, 5, N) curvature moments of the window [k, k + H) at every step k.
    windows = np.lib.stride_tricks.sliding_window_view(_padded_curvature(curvature, n_h), n_h, axis=1)[:, :m]
    moments = np.ascontiguousarray((windows @ _horizon_constants(n_h)[0]).transpose(1, 2, 0))
    ref = np.ascontiguousarray(proposals.transpose(1, 2, 0))  # (K, 3, N)
    # Shape: (K, S, N) column-major states, transposed once at the end.
    buf = np.empty((k_poses, EGO_STATE_DIM, n))
    buf[0] = np.asarray(initial_state, dtype=np.float64).reshape(EGO_STATE_DIM, 1)
    cmd = np.empty((m, 2, n))
    for k in range(m):
        cur = buf[k]
        cmd[k, 0], cmd[k, 1] = _command_columns(cur[S.X], cur[S.Y], cur[S.YAW], cur[S.VX], cur[S.STEER],
                                                ref[k, 0], ref[k, 1], ref[k, 2], v_ref[k], moments[k], n_h, dt,
                                                params)
        model.step_columns(cur, cmd[k, 0], cmd[k, 1], dt, buf[k + 1])
    return np.ascontiguousarray(buf.transpose(2, 0, 1)), np.ascontiguousarray(cmd.transpose(2, 0, 1))


def simulate_proposals(initial_state: np.ndarray, proposals: np.ndarray, dt: float = 0.1,
                       params: LQRParameters = DEFAULT_LQR, model: KinematicBicycle | None = None) -> np.ndarray:
    """``[N, K, S]`` simulated states of proposals ``[N, K, 3]``; see :func:`simulate_proposals_with_commands`."""
    return simulate_proposals_with_commands(initial_state, proposals, dt, params, model)[0]
