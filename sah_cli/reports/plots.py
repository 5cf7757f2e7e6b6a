"""Grouped bar plots of the report tables: one group per column (interPlan, each type or split), one
bar per planner row, the bootstrap interval as whiskers and the paper's figure as a black diamond."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd


def bar_plot(table: pd.DataFrame, columns: Sequence[tuple[str, str]], path: Path, title: str,
             confidence: float) -> None:
    """Write ``path`` (PNG) from a report table and its ``(key, label)`` columns."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k, _ in columns]
    n_rows, n_cols = len(table), len(keys)
    x = np.arange(n_cols, dtype=float)  # [C]
    width = 0.8 / max(n_rows, 1)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * n_cols + 2.0), 4.5), dpi=110)
    colors = plt.get_cmap("tab10")
    paper_drawn = False
    for i, (_, r) in enumerate(table.iterrows()):
        mean = np.array([float(r[k]) for k in keys])  # [C]
        lo = np.array([float(r[f"{k}_lo"]) for k in keys])
        hi = np.array([float(r[f"{k}_hi"]) for k in keys])
        paper = np.array([float(r[f"{k}_paper"]) for k in keys])
        pos = x - 0.4 + width * (i + 0.5)
        has = np.isfinite(mean)
        err = np.vstack([np.where(np.isfinite(lo), mean - lo, 0.0), np.where(np.isfinite(hi), hi - mean, 0.0)])
        ax.bar(pos[has], mean[has], width * 0.9, color=colors(i % 10), label=str(r["planner"]),
               yerr=err[:, has], capsize=2.5, error_kw={"elinewidth": 1.0, "ecolor": "0.2"})
        shown = np.isfinite(paper) & has  # the paper's figure beside a bar of ours
        if shown.any():
            ax.scatter(pos[shown], paper[shown], marker="D", s=18, color="black", zorder=3,
                       label=None if paper_drawn else "paper")
            paper_drawn = True
    ax.set_xticks(x, [label for _, label in columns], rotation=20 if n_cols > 6 else 0)
    ax.set_ylim(0, 105)
    ax.set_ylabel("score (x100)")
    ax.set_title(f"{title}\nwhiskers: {confidence * 100:g} % bootstrap interval over scenarios", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=min(4, n_rows + 1), loc="upper left", bbox_to_anchor=(0.0, -0.12 if n_cols > 6
                                                                                      else -0.08), frameon=False)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, bbox_inches="tight")  # the legend below the axes included
    plt.close(fig)
    tmp.replace(path)
