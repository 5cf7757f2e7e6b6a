"""The SAH-Drive ablation (the paper's Table 3): the full planner and its five variants on one split.

``run_ablation`` runs one ``sah simulate`` per variant into ``<out>/<variant>/`` (each a normal,
resumable run folder) and writes ``<out>/ablation.csv`` / ``<out>/ablation.md``.
``ablation_table`` is the pure part: per-variant summaries in, Table 3 out (one row per variant in the
paper's order; the overall score, then every scenario type in the order of the summary tables; each
score with its change against the full planner in percent). Given the per-scenario results as well,
it adds the paired difference of each variant's overall score against the full planner's, with a
percentile bootstrap interval over the scenarios both ran (:func:`paired_difference`): whether a
variant's lead or lag is more than the scenario-to-scenario luck of one run.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from contextlib import redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sah_cli.types import SahError

#: The full planner every change is measured against.
FULL = "sah_drive"
#: Variant (planner config) -> its row name in the paper's Table 3, in the paper's row order.
VARIANT_NAMES: dict[str, str] = {
    "sah_drive": "Original",
    "sah_learning_only": "Learning-Based",
    "sah_rule_only": "Rule-Based",
    "sah_score_rule": "Score Rule",
    "sah_scenario_rule": "Scenario Rule",
    "sah_neuron_only": "Decision Neuron",
}
#: Extra columns of the table when per-scenario results are given (:func:`ablation_table`).
DIFF_COLUMNS: tuple[str, ...] = ("diff", "diff_lo", "diff_hi", "paired")
#: Bootstrap of the paired difference (the report's defaults, conf/report.yaml).
BOOTSTRAP_RESAMPLES, BOOTSTRAP_CONFIDENCE = 2000, 0.95
#: The default run order (the full planner first, so its column of the table exists early).
DEFAULT_VARIANTS: tuple[str, ...] = ("sah_drive", "sah_rule_only", "sah_learning_only", "sah_score_rule",
                                     "sah_scenario_rule", "sah_neuron_only")


def check_variants(variants) -> list[str]:
    """The variants to run, in the given order without repeats; SahError (one line) for an unknown
    variant, an empty list, or a list without the full planner."""
    if variants is None:
        return list(DEFAULT_VARIANTS)
    if isinstance(variants, str):
        variants = [variants]
    picked: list[str] = []
    for v in variants:
        v = str(v)
        if v not in VARIANT_NAMES:
            raise SahError(f"unknown ablation variant '{v}'; valid: {', '.join(DEFAULT_VARIANTS)}")
        if v not in picked:
            picked.append(v)
    if FULL not in picked:
        raise SahError(f"ablate.variants must include {FULL}, the full planner every change is measured against "
                       f"(got: {', '.join(picked) or 'none'})")
    return picked


def overall_label(split: str) -> str:
    """The overall column's name: the paper's "interPlan", else the split's own name."""
    return "interPlan" if split == "interplan" else split


def _type_order(summaries: Iterable[pd.DataFrame]) -> list[str]:
    """Every scenario type of the summaries, in the summary tables' order (each summary already is)."""
    from sah_cli.reports.tables import TYPE_ORDER

    seen: set[str] = set()
    for s in summaries:
        seen |= set(s["scenario_type"]) - {"overall"}
    return [t for t in TYPE_ORDER if t in seen] + sorted(seen - set(TYPE_ORDER))


def pct_change(score: float, base: float) -> float:
    """Change of ``score`` against ``base`` in percent; nan where it is undefined (a nan, or a base
    of 0 with a non-zero score; 0 against 0 is no change)."""
    if not (math.isfinite(score) and math.isfinite(base)):
        return float("nan")
    if base == 0:
        return 0.0 if score == 0 else float("nan")
    return (score - base) / base * 100.0


@dataclass(frozen=True)
class PairedDifference:
    """A variant's overall score minus the full planner's, over the ``n`` scenarios both ran [points
    x100]: the mean per-scenario difference and its percentile bootstrap interval ``[lo, hi]`` (nan
    with fewer than two common scenarios)."""

    mean: float
    lo: float
    hi: float
    n: int


def scenario_scores(results: pd.DataFrame) -> pd.Series:
    """Per-scenario score (x100, as results.csv holds it) of one run's results, indexed by
    ``scenario_id`` (a failed scenario counts 0, as in the summaries)."""
    score = results["score"].where(results["status"] == "ok", 0.0).astype(float)
    return pd.Series(score.to_numpy(), index=results["scenario_id"].astype(str).to_numpy())


def paired_difference(full: pd.Series, variant: pd.Series, resamples: int = BOOTSTRAP_RESAMPLES,
                      confidence: float = BOOTSTRAP_CONFIDENCE, seed: int = 0) -> PairedDifference:
    """``variant - full`` per scenario (both ``scenario_scores``), paired by scenario id.

    The interval resamples the scenarios (not the two runs separately), so a difference carried by a
    few scenarios gets a wide interval; :func:`sah_cli.reports.stats.bootstrap_ci` with ``seed``.
    """
    from sah_cli.reports.stats import bootstrap_ci

    common = full.index.intersection(variant.index, sort=False)
    d = (variant.loc[common] - full.loc[common]).to_numpy(dtype=float)  # [n]
    if len(d) == 0:
        return PairedDifference(float("nan"), float("nan"), float("nan"), 0)
    lo, hi = bootstrap_ci(d, resamples, confidence, seed)
    return PairedDifference(float(d.mean()), lo, hi, len(d))


def ablation_table(summaries: Mapping[str, pd.DataFrame], split: str,
                   results: Mapping[str, pd.DataFrame] | None = None, resamples: int = BOOTSTRAP_RESAMPLES,
                   confidence: float = BOOTSTRAP_CONFIDENCE, seed: int = 0) -> pd.DataFrame:
    """Table 3 from per-variant summary frames (``summary_frame`` of each variant's results).

    One row per variant present, in the paper's order: ``variant`` (config name), ``name`` (the
    paper's), ``scenarios``, ``failed``, then for the overall column (``interPlan`` or the split
    name) and each scenario type a score column ``<col>`` and a change column ``<col>_pct`` (percent
    against the full planner; 0 in its own row). A type a variant lacks is nan.

    With ``results`` (each variant's results frame) the table ends with the paired difference of the
    overall score against the full planner (:func:`paired_difference`): ``diff``, ``diff_lo``,
    ``diff_hi`` [points] and ``paired`` (the scenarios both ran); 0 / 0 / 0 in the full planner's row.
    """
    unknown = sorted(set(summaries) - set(VARIANT_NAMES))
    if unknown:
        raise SahError(f"unknown ablation variant '{unknown[0]}'; valid: {', '.join(DEFAULT_VARIANTS)}")
    if FULL not in summaries:
        raise SahError(f"no {FULL} results: the ablation table measures every variant against the full planner")
    overall = overall_label(split)
    types = _type_order(summaries.values())
    scores = {}
    for v, s in summaries.items():
        by_type = dict(zip(s["scenario_type"], s["score"].astype(float)))
        scores[v] = {overall: by_type.get("overall", float("nan")), **{t: by_type.get(t, float("nan")) for t in types}}
    base = scores[FULL]
    rows = []
    for v in VARIANT_NAMES:
        if v not in summaries:
            continue
        s = summaries[v].set_index("scenario_type")
        row = {"variant": v, "name": VARIANT_NAMES[v],
               "scenarios": int(s.loc["overall", "scenarios"]) if "overall" in s.index else 0,
               "failed": int(s.loc["overall", "failed"]) if "overall" in s.index else 0}
        for col in (overall, *types):
            row[col] = scores[v][col]
            row[f"{col}_pct"] = pct_change(scores[v][col], base[col])
        if results is not None:
            if v not in results or FULL not in results:
                raise SahError(f"no per-scenario results for {v if v not in results else FULL}: the paired "
                               "difference needs every variant's results")
            pd_ = paired_difference(scenario_scores(results[FULL]), scenario_scores(results[v]), resamples,
                                    confidence, seed)
            row.update(diff=pd_.mean, diff_lo=pd_.lo, diff_hi=pd_.hi, paired=pd_.n)
        rows.append(row)
    return pd.DataFrame(rows)


def score_columns(table: pd.DataFrame) -> list[str]:
    """The score columns of an ablation table (overall first, then the types), without the pct ones."""
    return [c for c in table.columns if c not in ("variant", "name", "scenarios", "failed", *DIFF_COLUMNS)
            and not c.endswith("_pct")]


def ablation_markdown(table: pd.DataFrame, floatfmt: str = "{:.1f}") -> str:
    """Table 3 as a GitHub Markdown table: ``Variant``, then each score with its change, e.g.
    ``62.0 (-3.13%)``; the full planner's row shows its scores alone, as in the paper."""
    cols = score_columns(table)
    paired = "diff" in table.columns
    head = [*cols, f"Δ vs {VARIANT_NAMES[FULL]} [CI]"] if paired else cols
    lines = ["| Variant | " + " | ".join(head) + " |", "|---|" + "|".join("---:" for _ in head) + "|"]
    for _, r in table.iterrows():
        cells = []
        for c in cols:
            v, p = float(r[c]), float(r[f"{c}_pct"])
            if np.isnan(v):
                cells.append("-")
            elif r["variant"] == FULL:
                cells.append(floatfmt.format(v))
            else:
                cells.append(f"{floatfmt.format(v)} ({'n/a' if np.isnan(p) else f'{p:.2f}%'})")
        if paired:
            cells.append(_diff_cell(r))
        lines.append(f"| {r['name']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _diff_cell(r: pd.Series) -> str:
    """``+4.5 [-0.9, 10.6]`` (points), ``-`` in the full planner's row."""
    if r["variant"] == FULL:
        return "-"
    d, lo, hi = float(r["diff"]), float(r["diff_lo"]), float(r["diff_hi"])
    if np.isnan(d):
        return "n/a"
    return f"{d:+.1f}" + ("" if np.isnan(lo) else f" [{lo:+.1f}, {hi:+.1f}]")


def write_ablation(out: Path, table: pd.DataFrame, split: str, confidence: float = BOOTSTRAP_CONFIDENCE,
                   resamples: int = BOOTSTRAP_RESAMPLES) -> str:
    """Write ``ablation.csv`` (numeric) and ``ablation.md``; return the Markdown table."""
    from sah_cli.reports.tables import write_atomic

    md = ablation_markdown(table)
    failed = table[table["failed"] > 0]
    notes = "".join(f"\n{r['name']} ({r['variant']}): {int(r['failed'])} of {int(r['scenarios'])} scenarios failed "
                    "(scored 0)." for _, r in failed.iterrows())
    text = (f"# SAH-Drive ablation: {split}\n\nScores x100 (mean over scenarios; failed scenarios count as 0); "
            f"in brackets the change against the full planner ({FULL}). Run folders: `<variant>/` beside this "
            f"file.\n\n{md}{notes}{chr(10) if notes else ''}")
    if "diff" in table.columns:
        text += (f"\nΔ: the variant's overall score minus the full planner's, in points, mean over the scenarios "
                 f"both ran; in brackets its {confidence:.0%} percentile bootstrap interval over those scenarios "
                 f"({resamples} resamples, paired). An interval that contains 0 is a difference one run cannot "
                 "tell from the luck of its scenarios and samples.\n")
    write_atomic(out / "ablation.csv", lambda p: table.to_csv(p, index=False, float_format="%.4f"))
    write_atomic(out / "ablation.md", lambda p: p.write_text(text))
    return md


def variant_results(run_dir: Path) -> pd.DataFrame:
    """The unrounded results of one variant's run folder."""
    path = run_dir / "results.parquet"
    if not path.exists():
        raise SahError(f"{run_dir}: no results.parquet (the variant's simulation did not finish)")
    return pd.read_parquet(path)


def run_ablation(cfgs: Mapping[str, object], out: Path, split: str, simulate: Callable[[object], int],
                 say: Callable[[str], None] = print, simulate_stdout=None, resamples: int = BOOTSTRAP_RESAMPLES,
                 confidence: float = BOOTSTRAP_CONFIDENCE, seed: int = 0) -> str:
    """Simulate each variant with ``simulate(cfg)`` (the ``sah simulate`` machinery; its run folder is
    ``cfg.out``, normally ``<out>/<variant>``), then write the ablation table into ``out``.

    ``say`` reports progress (which variant runs, its result); ``simulate_stdout`` (a stream) takes
    what each simulation prints, so that the caller's stdout carries the ablation table alone.
    ``resamples``, ``confidence``, ``seed``: the bootstrap of the paired differences.
    Returns the Markdown table.
    """
    from sah_cli.reports.tables import summary_frame

    out.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    summaries: dict[str, pd.DataFrame] = {}
    results: dict[str, pd.DataFrame] = {}
    for i, (variant, cfg) in enumerate(cfgs.items(), 1):
        run_dir = Path(cfg.out)
        say(f"[bold]ablate[/] variant {i}/{len(cfgs)}: {variant} ({VARIANT_NAMES[variant]}) -> {run_dir}")
        if simulate_stdout is None:
            rc = simulate(cfg)
        else:
            with redirect_stdout(simulate_stdout):
                rc = simulate(cfg)
        if rc:
            raise SahError(f"variant {variant}: simulation ended with exit status {rc}")
        results[variant] = variant_results(run_dir)
        summaries[variant] = summary_frame(results[variant])
        score = float(summaries[variant]["score"].iloc[-1]) if len(summaries[variant]) else float("nan")
        say(f"[bold]ablate[/] {variant}: {overall_label(split)} {score:.1f}  "
            f"(elapsed {time.monotonic() - start:.0f} s)")
    table = ablation_table(summaries, split, results, resamples, confidence, seed)
    return write_ablation(out, table, split, confidence, resamples)
