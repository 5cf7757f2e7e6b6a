"""The trajectory fusion of the learning branch (paper eq. p_fused, ``reference/sah_drive_facts.md`` 1.7)."""

from __future__ import annotations

import numpy as np


def fusion_weights(s_rule: float, s_learning: float, alpha: float) -> tuple[float, float]:
    """(w_rule, w_learning) = softmax(alpha s) over the two best scores, stabilised by s_max.

    With alpha = 5 on the 0-100 scale the fusion is nearly a hard switch: |dS| = 0.5 gives
    0.924 / 0.076, |dS| = 1 gives 0.9933.
    """
    s_max = max(s_rule, s_learning)
    e_rule = float(np.exp(alpha * (s_rule - s_max)))
    e_learning = float(np.exp(alpha * (s_learning - s_max)))
    total = e_rule + e_learning
    return e_rule / total, e_learning / total


def fuse_poses(rule: np.ndarray, learning: np.ndarray, w_rule: float) -> np.ndarray:
    """Blend two pose sequences ``[K, 3]`` (x, y, heading): positions linearly, headings through
    their sines and cosines, so that +-pi blends to +-pi and not to 0.

    Returns:
        ``[K, 3]`` fused poses, headings in (-pi, pi].
    """
    rule = np.asarray(rule, dtype=np.float64)
    learning = np.asarray(learning, dtype=np.float64)
    w_l = 1.0 - w_rule
    out = np.empty_like(rule[:, :3])
    out[:, :2] = w_rule * rule[:, :2] + w_l * learning[:, :2]
    c = w_rule * np.cos(rule[:, 2]) + w_l * np.cos(learning[:, 2])
    s = w_rule * np.sin(rule[:, 2]) + w_l * np.sin(learning[:, 2])
    out[:, 2] = np.arctan2(s, c)
    return out
