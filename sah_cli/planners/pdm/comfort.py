"""PDM scorer, comfort term: nuPlan's six comfort checks on batches of simulated states.

Re-implements PDM's ``pdm_comfort_metrics`` (pdm_nuplan_facts.md A.11, item 6). The signals are
Savitzky-Golay filtered exactly like ``scipy.signal.savgol_filter(..., mode="interp")`` (which PDM
calls): interior samples use the centred least-squares polynomial (for an even window the fit is
evaluated half a sample after the sample, as scipy does), the first and last ``window // 2``
samples use the polynomial fitted to the first / last window. Every filter is a linear map, built
once per (length, window, order, derivative, step) as a ``[T, T]`` matrix, so a batch of ``N``
signals costs one matrix product.

Signals (``T`` states at spacing ``dt``):

- longitudinal / lateral acceleration: ``AX`` / ``AY`` smoothed (order 2, window ``T``);
- jerk / longitudinal jerk: first derivative (order 2, window ``T``) of ``|(AX, AY)|`` / ``AX``
  smoothed with order 2, window 8;
- yaw rate / yaw acceleration: first (order 2) / second (order 3) derivative of the unwrapped
  heading with window 5 (PDM does not forward its window argument, so scipy's 5 applies).

Each signal is rounded to 8 decimals, and every bound is strict.
"""

from __future__ import annotations

from functools import lru_cache
from math import factorial

import numpy as np

from sah_cli.geometry import Array
from sah_cli.planners.pdm.config import ComfortBounds
from sah_cli.types import StateIdx

S = StateIdx
_DECIMALS = 8
ACCEL_WINDOW = 8  # PDM's default smoothing window of the acceleration inside the jerk
YAW_WINDOW = 5


@lru_cache(maxsize=64)
def savgol_matrix(n: int, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """``[n, n]`` M with ``M @ x`` = ``savgol_filter(x, window, polyorder, deriv, delta, mode="interp")``.

    ``window`` is clipped to ``n``; it must exceed ``polyorder``.
    """
    window = min(window, n)
    if polyorder >= window:
        raise ValueError(f"savgol_matrix: polyorder {polyorder} must be < window {window}")
    half = window // 2
    out = np.zeros((n, n))

    def row(start: int, pos: float) -> np.ndarray:
        x = np.arange(window) - pos
        vander = np.vander(x, polyorder + 1, increasing=True)
        # value of the deriv-th derivative at x = 0: deriv! * (coefficient deriv)
        return factorial(deriv) * np.linalg.pinv(vander)[deriv] / delta**deriv

    for i in range(n):
        if i < half:
            start, pos = 0, float(i)
        elif i >= n - half:
            start = n - window
            pos = float(i - start)
        elif window % 2:
            start, pos = i - half, float(half)
        else:  # even window: scipy evaluates the centred fit at i + 0.5
            start, pos = i - half + 1, half - 0.5
        out[i, start:start + window] = row(start, pos)
    out.flags.writeable = False
    return out


def _filter(signal: Array, window: int, polyorder: int, deriv: int = 0, delta: float = 1.0) -> Array:
    """Savitzky-Golay filter along the last axis of ``[..., T]``, rounded to 8 decimals."""
    m = savgol_matrix(signal.shape[-1], window, polyorder, deriv, float(delta))
    return np.round(signal @ m.T, _DECIMALS)


def phase_unwrap(headings: Array) -> Array:
    """Headings ``[..., T]`` made continuous (nuPlan ``phase_unwrap``)."""
    two_pi = 2.0 * np.pi
    adjust = np.zeros_like(headings)
    adjust[..., 1:] = np.cumsum(np.round(np.diff(headings, axis=-1) / two_pi), axis=-1)
    return headings - two_pi * adjust


def comfort_signals(states: Array, dt: float) -> dict[str, Array]:
    """The six comfort signals ``[N, T]`` of simulated states ``[N, T, S]``."""
    n_t = states.shape[1]
    ax, ay = states[..., S.AX], states[..., S.AY]
    smooth = _filter(np.hypot(ax, ay), ACCEL_WINDOW, 2)
    smooth_x = _filter(ax, ACCEL_WINDOW, 2)
    heading = phase_unwrap(states[..., S.YAW])
    return {
        "lon_accel": _filter(ax, n_t, 2),
        "lat_accel": _filter(ay, n_t, 2),
        "jerk": _filter(smooth, n_t, 2, 1, dt),
        "lon_jerk": _filter(smooth_x, n_t, 2, 1, dt),
        "yaw_accel": _filter(heading, YAW_WINDOW, 3, 2, dt),
        "yaw_rate": _filter(heading, YAW_WINDOW, 2, 1, dt),
    }


def comfort_checks(states: Array, dt: float, bounds: ComfortBounds) -> dict[str, np.ndarray]:
    """Each of the six checks ``[N]`` (True = within its strict bounds over all states)."""
    sig = comfort_signals(states, dt)
    return {
        "lon_accel": ((sig["lon_accel"] > bounds.min_lon_accel) & (sig["lon_accel"] < bounds.max_lon_accel)).all(-1),
        "lat_accel": (np.abs(sig["lat_accel"]) < bounds.max_abs_lat_accel).all(-1),
        "jerk": (np.abs(sig["jerk"]) < bounds.max_abs_jerk).all(-1),
        "lon_jerk": (np.abs(sig["lon_jerk"]) < bounds.max_abs_lon_jerk).all(-1),
        "yaw_accel": (np.abs(sig["yaw_accel"]) < bounds.max_abs_yaw_accel).all(-1),
        "yaw_rate": (np.abs(sig["yaw_rate"]) < bounds.max_abs_yaw_rate).all(-1),
    }


def is_comfortable(states: Array, dt: float, bounds: ComfortBounds) -> np.ndarray:
    """``[N]`` 1.0 where all six comfort checks hold, else 0.0."""
    checks = comfort_checks(states, dt, bounds)
    return np.logical_and.reduce(list(checks.values())).astype(np.float64)
