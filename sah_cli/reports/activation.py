"""The learning planner's activation rate over whole splits, from ``results.csv`` run folders
(``sah simulate`` / ``sah ablate`` outputs): the paper's "activation rate" per scenario type.

Reads result rows only. Used by ``sah profile`` (``profile.runs=[...]``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import pandas as pd

from sah_cli.types import SahError


def activation_table(runs: Sequence[tuple[str, pd.DataFrame]]) -> pd.DataFrame:
    """The learning planner's activation rate per split, run and scenario type.

    ``runs``: (run label, its results) (``results.csv``: ``split``, ``planner``, ``scenario_type``,
    ``status``, ``learning_activation``; its folder in ``attrs["path"]``). Rows: ``split``, ``run``,
    ``path``, ``planner``, ``scenario_type``
    (the paper's type order, then ``overall``), ``scenarios`` (finished ones that report an
    activation), ``failed`` (left out), ``activation`` (mean fraction), ``activated`` (scenarios
    with any learning frame).
    """
    from sah_cli.reports.tables import TYPE_ORDER

    rows = []
    for label, df in runs:
        ok = df["status"].astype(str) == "ok"
        act = pd.to_numeric(df["learning_activation"], errors="coerce")
        for split in dict.fromkeys(df["split"].astype(str)):
            d = df.assign(_ok=ok, _act=act)[df["split"].astype(str) == split]
            types = set(d["scenario_type"].astype(str))
            order = [t for t in TYPE_ORDER if t in types] + sorted(types - set(TYPE_ORDER))
            planner = ", ".join(dict.fromkeys(d["planner"].astype(str)))
            for t in [*order, "overall"]:
                g = d if t == "overall" else d[d["scenario_type"].astype(str) == t]
                good = g[g["_ok"] & g["_act"].notna()]["_act"]
                rows.append({"split": split, "run": label, "path": str(df.attrs.get("path", "")),
                             "planner": planner, "scenario_type": t,
                             "scenarios": len(good), "failed": int((~g["_ok"]).sum()),
                             "activation": float(good.mean()) if len(good) else float("nan"),
                             "activated": int((good > 0).sum())})
    return pd.DataFrame(rows, columns=["split", "run", "path", "planner", "scenario_type", "scenarios", "failed",
                                       "activation", "activated"])


def activation_markdown(table: pd.DataFrame) -> str:
    """One Markdown table per split: a row per scenario type (then overall), a column per run; a
    cell is the mean activation in percent and, in brackets, the scenarios with any learning frame."""
    parts = []
    for split in dict.fromkeys(table["split"]):
        t = table[table["split"] == split]
        runs = list(dict.fromkeys(t["run"]))
        lines = [f"### {split}", "", "| scenario type | " + " | ".join(runs) + " |",
                 "|---|" + "|".join("---:" for _ in runs) + "|"]
        for st in dict.fromkeys(t["scenario_type"]):
            cells = []
            for run in runs:
                c = t[(t["run"] == run) & (t["scenario_type"] == st)]
                if c.empty or not c["scenarios"].iloc[0]:
                    cells.append("-")
                else:
                    r = c.iloc[0]
                    cells.append(f"{100 * r['activation']:.2f} % ({int(r['activated'])}/{int(r['scenarios'])})")
            name = f"**{st}**" if st == "overall" else st
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        failed = t[(t["scenario_type"] == "overall") & (t["failed"] > 0)]
        for _, r in failed.iterrows():
            lines.append(f"\n{r['run']}: {int(r['failed'])} failed scenario(s) left out.")
        parts.append("\n".join(lines) + "\n")
    return "\n".join(parts)


def _read_results(path: Path) -> pd.DataFrame:
    try:
        df = pd.read_csv(path)
    except (OSError, ValueError) as exc:
        raise SahError(f"profile.runs: cannot read {path}: {str(exc).splitlines()[0]}") from None
    missing = [c for c in ("split", "planner", "scenario_type", "status") if c not in df.columns]
    if missing:
        raise SahError(f"profile.runs: {path} is not a sah results table (no {', '.join(missing)} column)")
    if "learning_activation" not in df.columns:
        hint = " (it has learning_rate: written by an older sah; re-run sah simulate)" \
            if "learning_rate" in df.columns else ""
        raise SahError(f"profile.runs: {path} has no learning_activation column{hint}")
    if df.empty:
        raise SahError(f"profile.runs: {path} has no rows")
    if not pd.to_numeric(df["learning_activation"], errors="coerce").notna().any():
        planners = ", ".join(dict.fromkeys(df["planner"].astype(str)))
        raise SahError(f"profile.runs: {path}: no scenario reports a learning activation (planner {planners} has "
                       "no rule / learning stages; give a SAH-Drive run folder)")
    return df


def load_runs(dirs: Iterable) -> list[tuple[str, pd.DataFrame]]:
    """(run label, results) of every given run folder (a ``sah simulate`` folder, or a folder of
    them such as a ``sah ablate`` one), the folder in ``results.attrs["path"]``; SahError, one line,
    for a folder that is not one. A label is the planner, with the observation and then the folder's
    name where that is needed to tell two runs of one split apart."""
    found: list[tuple[Path, pd.DataFrame]] = []
    for d in dirs:
        p = Path(str(d)).expanduser()
        if not p.is_dir():
            raise SahError(f"profile.runs: {p} is not a folder")
        if (p / "results.csv").is_file():
            found.append((p, _read_results(p / "results.csv")))
            continue
        subs = sorted(q for q in p.iterdir() if (q / "results.csv").is_file())
        if not subs:
            raise SahError(f"profile.runs: {p} has no results.csv (not a finished sah simulate run folder)")
        found.extend((q, _read_results(q / "results.csv")) for q in subs)
    if len({str(p.resolve()) for p, _ in found}) < len(found):
        raise SahError("profile.runs: a run folder is given twice")
    def names(df: pd.DataFrame, col: str) -> str:
        return ", ".join(dict.fromkeys(df[col].astype(str))) if col in df.columns else "?"

    def key(p: Path, df: pd.DataFrame, level: int) -> tuple:
        label = names(df, "planner")
        if level >= 1:
            label += f" / {names(df, 'observation')}"
        if level >= 2:
            label += f" ({p.name})"
        if level >= 3:
            label = f"{names(df, 'planner')} ({p})"
        return tuple(dict.fromkeys(df["split"].astype(str))), label

    out: list[tuple[str, pd.DataFrame]] = []
    for p, df in found:
        # the planner's name, with the observation and then the folder where that tells runs of a split apart
        level = 0
        while level < 3 and [key(q, d, level) for q, d in found].count(key(p, df, level)) > 1:
            level += 1
        df.attrs["path"] = str(p)
        out.append((key(p, df, level)[1], df))
    return out
