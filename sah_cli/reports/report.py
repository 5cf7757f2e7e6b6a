"""``sah report``: the paper's Tables 1 and 2 from run folders, beside the published figures.

- Table 1: interPlan per scenario type, one row per planner (configuration); the overall
  ``interPlan`` score, then each type.
- Table 2: planner x split x observation: interPlan, Val14 (R / NR), Test14-Random (R / NR),
  Test14-Hard (R / NR), then any other split or observation present.

Every score is the mean over scenarios (x100; a failed scenario counts 0, as in the run's own
summary) with a percentile bootstrap interval over scenarios; runs of one configuration with several
seeds are pooled (the scenario score is its mean over seeds) and their spread is the standard
deviation of the per-seed means. Beside each score: the paper's figure (``paper_figures.csv``) and the
difference, ours - paper. The tables are pure functions of a :class:`~sah_cli.reports.runs.Collection`;
``write_report`` writes ``report.md``, ``table1.csv``, ``table2.csv``, ``runs.csv`` and the plots.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sah_cli.reports.paper import PaperFigures
from sah_cli.reports.runs import MARK_GENERATOR, MARK_SCENARIOS, Collection
from sah_cli.reports.stats import CellStats, cell_stats
from sah_cli.types import LONG_TAIL_TYPES, SahError

#: Table 1's column names, as the paper abbreviates them.
TYPE_LABELS = {"overall": "interPlan", "construction_zone": "Constr.", "accident_zone": "Acc.",
               "jaywalker": "Jayw.", "nudge": "Nudge", "overtake": "Overt.", "low_traffic_density": "LTD",
               "medium_traffic_density": "MTD", "high_traffic_density": "HTD"}
#: Table 2's columns in the paper's order: (split, observation).
TABLE2_COLUMNS: tuple[tuple[str, str], ...] = (
    ("interplan", "interplan"), ("val14", "reactive"), ("val14", "nonreactive"), ("test14-random", "reactive"),
    ("test14-random", "nonreactive"), ("test14-hard", "reactive"), ("test14-hard", "nonreactive"))
SPLIT_LABELS = {"interplan": "interPlan", "val14": "Val14", "test14-random": "Test14-Random",
                "test14-hard": "Test14-Hard"}
OBS_SHORT = {"reactive": "R", "nonreactive": "NR"}
#: Planner configs compared with another planner's published figures: the reduced-budget Diffusion-ES
#: (conf/planner/diffusion_es_fast.yaml) stands in for the paper's Diffusion-ES.
PAPER_ALIASES = {"diffusion_es_fast": "diffusion_es"}
#: Per-column fields of the table CSVs, after the score itself (``<key>``).
FIELDS = ("lo", "hi", "sd", "n", "seeds", "paper", "diff", "mark")


@dataclass(frozen=True)
class Settings:
    """The statistics settings (``report.bootstrap.*`` and ``seed`` of conf/report.yaml)."""

    resamples: int = 2000
    confidence: float = 0.95
    seed: int = 0


@dataclass(frozen=True)
class Report:
    collection: Collection
    table1: pd.DataFrame | None
    table2: pd.DataFrame | None
    columns1: tuple[tuple[str, str], ...]  # (csv key, header)
    columns2: tuple[tuple[str, str], ...]


def table2_key(split: str, observation: str) -> str:
    """CSV key of a Table 2 column: ``interplan``, ``val14_R``, ``test14-hard_NR``, ``av2_nonreactive``."""
    if (split, observation) == ("interplan", "interplan"):
        return "interplan"
    return f"{split}_{OBS_SHORT.get(observation, observation)}"


def table2_label(split: str, observation: str) -> str:
    if (split, observation) == ("interplan", "interplan"):
        return "interPlan"
    return f"{SPLIT_LABELS.get(split, split)} ({OBS_SHORT.get(observation, observation)})"


def _fields(st: CellStats | None, paper: float | None, mark: str) -> dict:
    p = float("nan") if paper is None else float(paper)
    if st is None:
        return {"": float("nan"), "lo": float("nan"), "hi": float("nan"), "sd": float("nan"), "n": 0, "seeds": 0,
                "paper": p, "diff": float("nan"), "mark": ""}
    return {"": st.mean, "lo": st.lo, "hi": st.hi, "sd": st.sd, "n": st.n, "seeds": st.seeds, "paper": p,
            "diff": st.mean - p, "mark": mark}


def _row_head(coll: Collection, r: int, seeds: set) -> dict:
    row = coll.rows[r]
    shown = sorted(seeds, key=lambda s: (s is None, s if s is not None else 0))
    return {"planner": row.label, "config": row.planner,
            "seeds": ";".join("?" if s is None else str(s) for s in shown)}


def _paper_name(planner: str) -> str:
    return PAPER_ALIASES.get(planner, planner)


def _stats(scores: np.ndarray, s: Settings) -> CellStats:
    return cell_stats(scores, s.resamples, s.confidence, s.seed)


def build_table1(coll: Collection, paper: PaperFigures, s: Settings) -> tuple[pd.DataFrame, tuple]:
    """Table 1 (one row per row of the collection with interplan / interplan results); SahError
    when there are none."""
    cells = [c for c in coll.cells if (c.split, c.observation) == ("interplan", "interplan")]
    if not cells:
        have = sorted({f"{c.split}/{c.observation}" for c in coll.cells})
        raise SahError("table 1 needs interplan results (split interplan, observation interplan) and none of the "
                       f"run folders has them (found: {', '.join(have)}); leave it out with report.tables=[2]")
    present = {t for c in cells for t in c.scenario_types}
    types = [t for t in LONG_TAIL_TYPES if t in present] + sorted(present - set(LONG_TAIL_TYPES))
    keys = ["overall", *types]
    rows = []
    for c in cells:
        scores = c.scores()
        st_types = np.asarray(c.scenario_types)
        row = {**_row_head(coll, c.row, set(c.seeds)), "scenarios": len(c.scenario_ids),
               "failed": int(max(p.failed for p in c.parts))}
        for key in keys:
            sel = scores if key == "overall" else scores[st_types == key]
            st = _stats(sel, s) if len(sel) else None
            fig = paper.table1.get((_paper_name(coll.rows[c.row].planner), key))
            for f, v in _fields(st, None if fig is None else fig.value, c.mark).items():
                row[f"{key}_{f}" if f else key] = v
        rows.append(row)
    return pd.DataFrame(rows), tuple((k, TYPE_LABELS.get(k, k)) for k in keys)


def build_table2(coll: Collection, paper: PaperFigures, s: Settings) -> tuple[pd.DataFrame, tuple]:
    """Table 2 (one row per row of the collection, one column per split / observation present, the
    paper's first); SahError when no run has results on a split of the paper's Table 2."""
    present = {(c.split, c.observation) for c in coll.cells}
    cols = [sc for sc in TABLE2_COLUMNS if sc in present]
    if not cols:
        have = ", ".join(sorted(f"{a}/{b}" for a, b in present))
        raise SahError("table 2 needs results on interplan, val14, test14-random or test14-hard (reactive or "
                       f"non-reactive) and the run folders have only {have}; leave it out with report.tables=[1]")
    cols += sorted(present - set(TABLE2_COLUMNS))
    rows = []
    for r in range(len(coll.rows)):
        mine = {(c.split, c.observation): c for c in coll.cells if c.row == r}
        row = _row_head(coll, r, {sd for c in mine.values() for sd in c.seeds})
        for split, obs in cols:
            c = mine.get((split, obs))
            st = _stats(c.scores(), s) if c is not None else None
            fig = paper.table2.get((_paper_name(coll.rows[r].planner), split, obs))
            key = table2_key(split, obs)
            for f, v in _fields(st, None if fig is None else fig.value, c.mark if c else "").items():
                row[f"{key}_{f}" if f else key] = v
        rows.append(row)
    return pd.DataFrame(rows), tuple((table2_key(a, b), table2_label(a, b)) for a, b in cols)


# ---------------------------------------------------------------------------------------------
# Markdown


def _score_cell(r: pd.Series, key: str) -> str:
    m = float(r[key])
    if np.isnan(m):
        return "-"
    lo, hi, sd = float(r[f"{key}_lo"]), float(r[f"{key}_hi"]), float(r[f"{key}_sd"])
    text = f"{m:.1f} [{lo:.1f}, {hi:.1f}]" if np.isfinite(lo) else f"{m:.1f} (n={int(r[f'{key}_n'])})"
    if np.isfinite(sd):
        text += f" ±{sd:.1f}"
    return text + str(r[f"{key}_mark"] or "")


def table_markdown(table: pd.DataFrame, columns: Sequence[tuple[str, str]]) -> str:
    """A report table as Markdown: ``Planner | Seeds``, then per column the score with its interval
    (and ± the spread across seeds), the paper's figure and the difference."""
    head = ["Planner", "Seeds"]
    for _, label in columns:
        head += [label, "paper", "Δ"]
    lines = ["| " + " | ".join(head) + " |", "|---|---|" + "|".join("---:" for _ in head[2:]) + "|"]
    for _, r in table.iterrows():
        cells = [str(r["planner"]), str(r["seeds"]).replace(";", ", ")]
        for key, _ in columns:
            p, d = float(r[f"{key}_paper"]), float(r[f"{key}_diff"])
            cells += [_score_cell(r, key), "-" if np.isnan(p) else f"{p:.0f}", "-" if np.isnan(d) else f"{d:+.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def runs_frame(coll: Collection) -> pd.DataFrame:
    """One line per run part used: the row it feeds, split, observation, seed, scenarios, folder."""
    out = []
    for c in coll.cells:
        for p in c.parts:
            out.append({"row": coll.rows[c.row].label, "planner": p.planner, "split": p.split,
                        "observation": p.observation, "seed": p.seed, "scenarios": len(p.scenario_ids),
                        "failed": p.failed, "generator_version": p.generator_version or "",
                        "score": float(np.mean(p.scores)), "folder": str(p.path)})
    return pd.DataFrame(out)


def build_report(coll: Collection, paper: PaperFigures, s: Settings, tables: Sequence[int] = (1, 2)) -> Report:
    t1 = c1 = t2 = c2 = None
    if 1 in tables:
        t1, c1 = build_table1(coll, paper, s)
    if 2 in tables:
        t2, c2 = build_table2(coll, paper, s)
    return Report(coll, t1, t2, c1 or (), c2 or ())


def report_markdown(rep: Report, s: Settings, plots: Sequence[str] = ()) -> str:
    n_runs = len({str(p.path) for c in rep.collection.cells for p in c.parts})
    text = [
        "# sah report\n",
        f"{n_runs} run folder(s) (listed in `runs.csv`). Scores x100: the mean over scenarios (a failed scenario "
        f"counts 0) with its {s.confidence * 100:g} % percentile bootstrap interval over scenarios in brackets "
        f"({s.resamples} resamples, seed {s.seed}; `n=1`: a single scenario, no interval). Runs of one "
        "configuration with several seeds are pooled (a scenario's score is its mean over the seeds); ± is the "
        "standard deviation of the per-seed means. `paper`: the published figure (Tables 1-3 of the paper, "
        "`sah_cli/reports/paper_figures.csv`); Δ = ours - paper. Our benchmark is generated, not nuPlan's: "
        "Δ compares patterns, not the same scenarios.\n",
    ]
    aliased = sorted({r.planner for r in rep.collection.rows if r.planner in PAPER_ALIASES})
    if aliased:
        text.append("Paper figures of " + ", ".join(f"{a}: the paper's {PAPER_ALIASES[a]}" for a in aliased) + ".\n")
    if rep.collection.notes:
        text.append("## Flags\n")
        text += [f"- {n}" for n in rep.collection.notes]
        text.append("")
    if rep.table1 is not None:
        text += ["## Table 1: interPlan per scenario type\n", table_markdown(rep.table1, rep.columns1)]
        if "table1.png" in plots:
            text.append("![Table 1](table1.png)\n")
    if rep.table2 is not None:
        text += ["## Table 2: splits, reactive (R) and non-reactive (NR) agents\n",
                 table_markdown(rep.table2, rep.columns2)]
        if "table2.png" in plots:
            text.append("![Table 2](table2.png)\n")
    marks = "".join({m for c in rep.collection.cells for m in c.mark})
    if marks:
        legend = {MARK_SCENARIOS: "other scenarios than the rest of the split",
                  MARK_GENERATOR: "another scenario generator version"}
        text.append("Marks: " + "; ".join(f"{m} {legend[m]}" for m in (MARK_SCENARIOS, MARK_GENERATOR)
                                          if m in marks) + " (see Flags).\n")
    return "\n".join(text)


def write_report(out: Path, rep: Report, s: Settings, plots: bool = True,
                 say: Callable[[str], None] = lambda _m: None) -> str:
    """Write the tables, runs.csv, the plots and report.md into ``out``; return report.md's text."""
    from sah_cli.reports.tables import write_atomic

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, table, cols in (("table1", rep.table1, rep.columns1), ("table2", rep.table2, rep.columns2)):
        if table is None:
            continue
        write_atomic(out / f"{name}.csv", lambda p, t=table: t.to_csv(p, index=False, float_format="%.4f"))
        if plots:
            from sah_cli.reports.plots import bar_plot

            title = ("Table 1: interPlan per scenario type" if name == "table1"
                     else "Table 2: splits, reactive (R) / non-reactive (NR)")
            bar_plot(table, cols, out / f"{name}.png", title, s.confidence)
            written.append(f"{name}.png")
        say(f"{name}: {len(table)} row(s), {len(cols)} column(s)")
    write_atomic(out / "runs.csv", lambda p: runs_frame(rep.collection).to_csv(p, index=False, float_format="%.4f"))
    md = report_markdown(rep, s, written)
    write_atomic(out / "report.md", lambda p: p.write_text(md))
    return md
