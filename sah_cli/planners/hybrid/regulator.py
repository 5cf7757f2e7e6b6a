"""The proposal-number regulator (paper section 3.2, ``reference/sah_drive_facts.md`` 1.6)."""

from __future__ import annotations

from sah_cli.planners.hybrid.config import RegulatorConfig


def next_num_proposals(n: int, best_diffusion: float, cfg: RegulatorConfig) -> int:
    """N for the next learning step: halved when the best diffusion score is above tau, doubled
    below, unchanged at exactly tau (or when the score is not a number), clipped to [N_min, N_max]."""
    if best_diffusion > cfg.tau:
        n = n // 2
    elif best_diffusion < cfg.tau:
        n = n * 2
    return max(cfg.n_min, min(int(n), cfg.n_max))
