"""Result tables: ``results.csv`` / ``results.parquet`` (one row per scenario) and the per-type
summary (``summary.csv`` / ``summary.md``, scores x100 as in the paper's tables).

Reports read result rows only; they never simulate.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from sah_cli.types import LONG_TAIL_TYPES, NUPLAN_TYPES

TYPE_ORDER = NUPLAN_TYPES + LONG_TAIL_TYPES


def results_frame(rows: Sequence[dict], columns: Sequence[str]) -> pd.DataFrame:
    df = pd.DataFrame(list(rows))
    for c in columns:
        if c not in df.columns:
            df[c] = np.nan
    return df[list(columns) + [c for c in df.columns if c not in columns]]


def write_atomic(path: Path, write) -> None:
    """Write ``path`` atomically: ``write(tmp)`` fills a sibling temporary path, then it replaces ``path``."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def write_results(out: Path, rows: Sequence[dict], columns: Sequence[str]) -> pd.DataFrame:
    """Write ``results.csv`` and ``results.parquet`` atomically; return the frame."""
    df = results_frame(rows, columns)
    write_atomic(out / "results.csv", lambda p: df.to_csv(p, index=False, float_format="%.6g"))
    write_atomic(out / "results.parquet", lambda p: df.to_parquet(p, index=False))
    return df


def summary_frame(df: pd.DataFrame) -> pd.DataFrame:
    """Per scenario type (in the paper's order) and overall: scenarios, failed, mean score x100.

    A failed scenario counts as score 0 (it did not drive), and is reported in ``failed``.
    """
    if df.empty:
        return pd.DataFrame(columns=["scenario_type", "scenarios", "failed", "score"])
    score = df["score"].where(df["status"] == "ok", 0.0).astype(float)
    d = df.assign(_score=score, _failed=(df["status"] != "ok").astype(int))
    order = [t for t in TYPE_ORDER if t in set(d["scenario_type"])] + sorted(
        set(d["scenario_type"]) - set(TYPE_ORDER))
    out = []
    for t in order:
        g = d[d["scenario_type"] == t]
        out.append({"scenario_type": t, "scenarios": len(g), "failed": int(g["_failed"].sum()),
                    "score": float(g["_score"].mean())})
    out.append({"scenario_type": "overall", "scenarios": len(d), "failed": int(d["_failed"].sum()),
                "score": float(d["_score"].mean())})
    return pd.DataFrame(out)


def markdown_table(df: pd.DataFrame, floatfmt: str = "{:.1f}") -> str:
    """A GitHub Markdown table of ``df`` (no extra dependency)."""
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---:" if df[c].dtype.kind in "fi" else "---"
                                                           for c in cols) + "|"]
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            if isinstance(v, (float, np.floating)):
                cells.append("-" if np.isnan(v) else floatfmt.format(v))
            else:
                cells.append(str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_summary(out: Path, df: pd.DataFrame, title: str) -> pd.DataFrame:
    summ = summary_frame(df)
    write_atomic(out / "summary.csv", lambda p: summ.to_csv(p, index=False, float_format="%.2f"))
    text = f"# {title}\n\nScores x100 (mean over scenarios; failed scenarios count as 0).\n\n" + markdown_table(summ)
    write_atomic(out / "summary.md", lambda p: p.write_text(text))
    return summ
