"""nuPlan's ``ego_is_comfortable``: the ego's smoothed accelerations, jerks, yaw rate and yaw
acceleration against the devkit's bounds, with the devkit's Savitzky-Golay filter (scipy's
``savgol_filter(..., mode="interp")``, re-implemented here so that no scipy is needed).

Cut from ``sah_cli/metrics/nuplan.py`` (the other closed-loop metrics); same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np

from sah_cli.geometry import Array
from sah_cli.sim.types import VehicleParameters
from sah_cli.types import StateIdx

# ego_is_comfortable bounds (strict): [m/s^2], [m/s^3], [rad/s], [rad/s^2]
MIN_LON_ACCEL, MAX_LON_ACCEL = -4.05, 2.40
MAX_ABS_LAT_ACCEL = 4.89
MAX_ABS_JERK = 8.37
MAX_ABS_LON_JERK = 4.13
MAX_ABS_YAW_ACCEL = 1.93
MAX_ABS_YAW_RATE = 0.95
ACCEL_WINDOW, ACCEL_POLY = 8, 2  # Savitzky-Golay smoothing of accelerations
JERK_WINDOW, JERK_POLY = 15, 2
YAW_WINDOW, YAW_RATE_POLY, YAW_ACCEL_POLY = 5, 2, 3  # the devkit does not forward its window 15
DECIMALS = 8

def savgol_coeffs(window: int, polyorder: int, deriv: int = 0, delta: float = 1.0,
                  pos: float | None = None) -> Array:
    """Savitzky-Golay weights ``[window]`` in dot order (sample k of the window gets weight k).

    Least-squares polynomial of degree ``polyorder`` through the window, differentiated ``deriv``
    times, evaluated at ``pos`` (default: the middle, ``window // 2 - 0.5`` for even windows, as
    scipy's ``savgol_coeffs``).
    """
    if polyorder >= window:
        raise ValueError(f"polyorder {polyorder} must be less than window {window}")
    half, rem = divmod(window, 2)
    if pos is None:
        pos = half - 0.5 if rem == 0 else half
    if deriv > polyorder:
        return np.zeros(window)
    t = np.arange(window, dtype=np.float64) - pos
    # Shape: (polyorder + 1, window) least-squares solution of the Vandermonde system.
    pinv = np.linalg.pinv(t[:, None] ** np.arange(polyorder + 1)[None])
    return pinv[deriv] * factorial(deriv) / delta**deriv


def savgol_filter(x: Array, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> Array:
    """Savitzky-Golay filter along the last axis with scipy's default ``mode="interp"``.

    Interior samples take the sliding-window fit (for an even window its centre sits half a
    sample after the output sample, as in scipy). The first and last ``window // 2`` samples take
    one polynomial fitted to the first / last ``window`` samples.

    Args:
        x: ``[..., N]`` samples, N >= window.
    Returns:
        ``[..., N]`` smoothed signal or its ``deriv``-th derivative (per unit of ``delta``).
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[-1]
    if window > n:
        raise ValueError(f"window {window} is longer than the signal ({n})")
    half = window // 2
    y = np.empty_like(x)
    interior = np.lib.stride_tricks.sliding_window_view(x, window, axis=-1) @ savgol_coeffs(
        window, polyorder, deriv, delta)
    y[..., window - half - 1: n - half] = interior
    # Edges: fit one polynomial to the first (last) window and evaluate it at the edge samples.
    t = np.arange(window, dtype=np.float64)
    pinv = np.linalg.pinv(t[:, None] ** np.arange(polyorder + 1)[None])  # (p + 1, window)
    j = np.arange(polyorder + 1)
    fall = np.array([factorial(int(a)) / factorial(int(a) - deriv) if a >= deriv else 0.0 for a in j])
    for sl, ev in ((slice(0, half), t[:half]), (slice(n - half, n), t[window - half:])):
        powers = np.where(j >= deriv, ev[:, None] ** np.maximum(j - deriv, 0)[None], 0.0) * fall[None]
        edge = powers @ pinv / delta**deriv  # (half, window)
        src = x[..., :window] if sl.start == 0 else x[..., n - window:]
        y[..., sl] = src @ edge.T
    return y


@dataclass(frozen=True)
class ComfortResult:
    """Result of :func:`ego_is_comfortable`.

    Attributes:
        score: 1 iff every check passes.
        checks: name -> passed, for lon_accel, lat_accel, jerk, lon_jerk, yaw_accel, yaw_rate.
        extremes: name -> the signal's extreme value (min and max for lon_accel, else max |.|).
    """

    score: float
    checks: dict
    extremes: dict


def ego_is_comfortable(ego: Array, dt: float, params: VehicleParameters) -> ComfortResult:
    """The devkit's ``ego_is_comfortable``: six strict bounds over the whole run.

    Accelerations come from the states as the devkit's ``center_acceleration_2d``: lon = AX +
    d (YAW_RATE^2 + YAW_ACC) with d = rear axle to centre, lat = AY, magnitude = |(AX, AY)|. They are
    Savitzky-Golay smoothed (poly 2, window 8) and rounded to 8 decimals. Jerks are SG derivatives
    (poly 2, window 15) of the smoothed accelerations. Yaw rate and yaw acceleration are SG first /
    second derivatives (poly 2 / 3, window 5) of the unwrapped rear-axle heading from the poses.
    Windows are shortened to the run length. A run of fewer than 4 frames cannot be judged and
    passes.
    """
    ego = np.asarray(ego, dtype=np.float64)
    T = len(ego)
    if T < YAW_ACCEL_POLY + 1:
        return ComfortResult(1.0, {}, {})
    d = params.rear_axle_to_center
    lon = ego[:, StateIdx.AX] + d * (ego[:, StateIdx.YAW_RATE] ** 2 + ego[:, StateIdx.YAW_ACC])
    lat = ego[:, StateIdx.AY]
    mag = np.hypot(ego[:, StateIdx.AX], ego[:, StateIdx.AY])
    # Shape: (3, T) smoothed lon / lat / magnitude accelerations.
    acc = np.round(savgol_filter(np.stack([lon, lat, mag]), min(ACCEL_WINDOW, T), ACCEL_POLY), DECIMALS)
    jerk = np.round(savgol_filter(acc[[0, 2]], min(JERK_WINDOW, T), JERK_POLY, deriv=1, delta=dt), DECIMALS)
    heading = np.unwrap(ego[:, StateIdx.YAW])
    w = min(YAW_WINDOW, T)
    yaw_rate = np.round(savgol_filter(heading, w, YAW_RATE_POLY, deriv=1, delta=dt), DECIMALS)
    yaw_acc = np.round(savgol_filter(heading, w, YAW_ACCEL_POLY, deriv=2, delta=dt), DECIMALS)
    checks = {
        "lon_accel": bool(np.all((acc[0] > MIN_LON_ACCEL) & (acc[0] < MAX_LON_ACCEL))),
        "lat_accel": bool(np.all(np.abs(acc[1]) < MAX_ABS_LAT_ACCEL)),
        "jerk": bool(np.all(np.abs(jerk[1]) < MAX_ABS_JERK)),
        "lon_jerk": bool(np.all(np.abs(jerk[0]) < MAX_ABS_LON_JERK)),
        "yaw_accel": bool(np.all(np.abs(yaw_acc) < MAX_ABS_YAW_ACCEL)),
        "yaw_rate": bool(np.all(np.abs(yaw_rate) < MAX_ABS_YAW_RATE)),
    }
    extremes = {
        "min_lon_accel": float(acc[0].min()), "max_lon_accel": float(acc[0].max()),
        "lat_accel": float(np.abs(acc[1]).max()), "jerk": float(np.abs(jerk[1]).max()),
        "lon_jerk": float(np.abs(jerk[0]).max()), "yaw_accel": float(np.abs(yaw_acc).max()),
        "yaw_rate": float(np.abs(yaw_rate).max()),
    }
    return ComfortResult(float(all(checks.values())), checks, extremes)
