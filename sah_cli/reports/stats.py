"""Score statistics of the report: the mean over scenarios with a percentile bootstrap interval, and the
spread across seeds when runs of one configuration with several seeds are pooled.

Pure functions of arrays; the only randomness is a ``numpy.random.Generator`` seeded by the caller.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from sah_cli.types import SahError


@dataclass(frozen=True)
class CellStats:
    """One table cell: the mean score over ``n`` scenarios (each the mean over ``seeds`` runs), its
    bootstrap interval ``[lo, hi]`` (nan with fewer than two scenarios) and ``sd``, the standard
    deviation across seeds of the per-seed means (nan with one seed)."""

    mean: float
    lo: float
    hi: float
    n: int
    seeds: int
    sd: float


def bootstrap_ci(values: np.ndarray, resamples: int, confidence: float, seed: int) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` ``[n]``, resampling scenarios with
    replacement ``resamples`` times from ``numpy.random.default_rng(seed)``.

    With fewer than two values there is nothing to resample: ``(nan, nan)``. Equal values give a
    zero-width interval at that value.
    """
    x = np.asarray(values, dtype=float)
    n = x.shape[0]
    if n < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(resamples, n))  # [B, n]
    means = x[idx].mean(axis=1)  # [B]
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def cell_stats(scores: np.ndarray, resamples: int, confidence: float, seed: int) -> CellStats:
    """Statistics of a score matrix ``[n scenarios, k seeds]`` (the same scenarios in every seed).

    The scenario score is its mean over the seeds; the cell's mean and interval are over those
    scenario scores, so the interval reflects the scenarios, not the number of seeds.
    """
    s = np.asarray(scores, dtype=float)
    if s.ndim != 2:
        raise ValueError(f"scores must be [scenarios, seeds], got shape {s.shape}")
    n, k = s.shape
    if n == 0:
        return CellStats(float("nan"), float("nan"), float("nan"), 0, k, float("nan"))
    per_scenario = s.mean(axis=1)  # [n]
    lo, hi = bootstrap_ci(per_scenario, resamples, confidence, seed)
    sd = float(np.std(s.mean(axis=0), ddof=1)) if k > 1 else float("nan")
    return CellStats(float(per_scenario.mean()), lo, hi, n, k, sd)


def check_bootstrap(boot: Mapping | None, key: str) -> tuple[int, float]:
    """``(resamples, confidence)`` from a config mapping ``{resamples, confidence}`` found at ``key``
    (e.g. ``report.bootstrap``); SahError (one line naming the key) for a missing or bad value."""
    boot = boot or {}
    try:
        resamples = int(boot.get("resamples"))
        confidence = float(boot.get("confidence"))
    except (TypeError, ValueError):
        raise SahError(f"{key}.resamples and {key}.confidence must be numbers") from None
    if resamples < 1:
        raise SahError(f"{key}.resamples must be >= 1, got {resamples}")
    if not 0.0 < confidence < 1.0:
        raise SahError(f"{key}.confidence must be in (0, 1), got {confidence}")
    return resamples, confidence
