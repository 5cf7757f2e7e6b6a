"""The paper's model-size and dataset-size studies (Tables 4 and 5): train, simulate with SAH-Drive, tabulate.

A study has one row per model (``model-size``: d8, d16, d32 on ``mini``) or per training dataset
(``dataset-size``: d16 on ``mini``, ``mini_singapore``, ``mini_singapore_boston``, every row with the
same training settings). Each row

1. gets a checkpoint: a given file (``study.checkpoints.<model>``, model-size only), the shipped d16
   when the row is (d16, mini) and the study's training settings are those it was trained with, or
   a ``sah train`` run into ``<out>/train/<row>/`` (resumed from its ``last.pt``; a finished run is
   not trained again, and its exported ``model.pt`` is what SAH-Drive loads);
2. is simulated by one ``sah simulate`` run of SAH-Drive (``model=<model> model.checkpoint=...``)
   into ``<out>/sim/<row>/``, a normal resumable run folder (a rerun skips its finished scenarios).

``study_table`` / ``study_markdown`` are the pure part: row records and per-row summaries in, the
table out. ``run_study`` writes ``study.csv``, ``study.md`` and ``study.png`` after every row.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from sah_cli.types import SahError

#: Study name -> the paper's table.
STUDIES: dict[str, str] = {"model-size": "Table 4", "dataset-size": "Table 5"}
MODELS: tuple[str, ...] = ("d8", "d16", "d32")
DATASETS: tuple[str, ...] = ("mini", "mini_singapore", "mini_singapore_boston")
#: (model, dataset) -> the shipped checkpoint trained on it with conf/train.yaml's defaults.
SHIPPED: dict[tuple[str, str], str] = {("d16", "mini"): "builtin:d16_mini.pt"}
#: Training settings that do not change the trained weights (ignored when comparing runs).
NEUTRAL_SETTINGS: tuple[str, ...] = ("resume", "threads")
#: The file SAH-Drive loads in a training run folder (``best.pt`` / ``last.pt`` without the optimizer).
EXPORTED = "model.pt"
#: Columns of the table that are not scores.
INFO_COLUMNS: dict[str, tuple[str, ...]] = {
    "model-size": ("model", "feature_dim", "parameters", "checkpoint_mb", "source", "dataset", "train_windows",
                   "steps", "best_step", "min_ade", "train_wall_s", "sim_s_per_scenario", "scenarios", "failed"),
    "dataset-size": ("dataset", "model", "log_pools", "logs", "train_windows", "val_windows", "windows", "source",
                     "parameters", "steps", "best_step", "min_ade", "train_wall_s", "sim_s_per_scenario",
                     "scenarios", "failed"),
}


def check_study(name: str | None) -> str:
    """The study name, or a one-line SahError listing the valid ones."""
    valid = ", ".join(STUDIES)
    if name is None or str(name).strip() == "":
        raise SahError(f"sah study needs a study name first: one of {valid} (e.g. `sah study model-size`)")
    if name not in STUDIES:
        raise SahError(f"unknown study '{name}'; valid: {valid}")
    return name


def check_names(values, valid: Sequence[str], key: str) -> list[str]:
    """``values`` (a list or one name) in the given order without repeats; SahError for an unknown
    or an empty choice."""
    if isinstance(values, str):
        values = [values]
    picked: list[str] = []
    for v in values or []:
        v = str(v)
        if v not in valid:
            raise SahError(f"{key}: unknown '{v}'; valid: {', '.join(valid)}")
        if v not in picked:
            picked.append(v)
    if not picked:
        raise SahError(f"{key} is empty; pick from {', '.join(valid)}")
    return picked


def training_key(settings: Mapping) -> dict:
    """The training settings that decide the weights (``Settings.plain()`` without the neutral ones)."""
    return {k: v for k, v in settings.items() if k not in NEUTRAL_SETTINGS}


def settings_diff(a: Mapping, b: Mapping) -> list[str]:
    """``key a vs b`` for every differing training setting (neutral ones ignored)."""
    ka, kb = training_key(a), training_key(b)
    return [f"{k} {ka.get(k)!r} vs {kb.get(k)!r}" for k in sorted(set(ka) | set(kb)) if ka.get(k) != kb.get(k)]


@dataclass(frozen=True)
class StudyRow:
    """One row of a study: where its checkpoint comes from and where it is simulated."""

    key: str  # the row's label: the model (model-size) or the dataset (dataset-size)
    model: str
    dataset: str
    source: str  # trained | shipped | given
    checkpoint: str  # the file SAH-Drive loads (a path, or builtin:NAME)
    train_dir: Path | None  # the training run folder (source "trained")
    sim_dir: Path
    settings: dict  # Settings.plain() of the row's training config (what a "trained" row uses)


# --- training ---------------------------------------------------------------------------------------

def training_state(train_dir: Path, settings: Mapping) -> str:
    """``new`` (nothing there), ``partial`` (a run to resume) or ``finished`` (every epoch trained) for a
    training run folder; SahError when it holds a run with other training settings."""
    metrics = train_dir / "metrics.json"
    if not metrics.exists():
        return "partial" if (train_dir / "last.pt").exists() else "new"
    try:
        m = json.loads(metrics.read_text())
        theirs = m["settings"]
        done = int(m["epochs_done"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SahError(f"{metrics} is unreadable ({type(exc).__name__}); remove {train_dir} to train it "
                       "again") from None
    diff = settings_diff(theirs, settings)
    if diff:
        raise SahError(f"{train_dir} holds a training run with other settings (there vs now: {'; '.join(diff[:3])}); "
                       "use another --out or remove that folder")
    return "finished" if done >= int(settings["epochs"]) and (train_dir / "last.pt").exists() else "partial"


def train_row(row: StudyRow, settings, cache_dir: Path | None, workers: int | None, console,
              pick: str = "best", say: Callable[[str], None] = print) -> Path:
    """Train (or resume, or skip when finished) ``row`` in ``row.train_dir``; export the checkpoint
    SAH-Drive loads (``pick``: best.pt or last.pt, without the optimizer) and return its path."""
    from sah_cli.planners.diffusion.checkpoint import export_checkpoint
    from sah_cli.planners.diffusion.train import prepare_data, train

    assert row.train_dir is not None
    state = training_state(row.train_dir, row.settings)
    exported = row.train_dir / EXPORTED
    if state == "finished":
        say(f"[bold]study[/] {row.key}: training finished earlier ({row.train_dir}); not retrained")
    else:
        exported.unlink(missing_ok=True)  # it belongs to an unfinished run
        data = prepare_data(settings, cache_dir, workers, console)
        say(f"[bold]study[/] {row.key}: {'resuming' if state == 'partial' else 'training'} {row.model} on "
            f"{data.name} ({len(data.train)} training / {len(data.val)} validation windows) -> {row.train_dir}")
        train(settings, row.train_dir, data, console=console)
    if not exported.exists():
        src = row.train_dir / f"{pick}.pt"
        if not src.exists():
            raise SahError(f"{row.train_dir}: no {pick}.pt after training (no epoch trained?); "
                           "set train.epochs >= 1")
        export_checkpoint(src, exported)
    return exported


# --- what a row's checkpoint says ---------------------------------------------------------------------

def pool_logs(pools: Sequence[str], per_type: int | None) -> dict[str, int]:
    """Logs of each training pool at ``dataset.per_type`` (what ``sah train`` generates)."""
    from sah_cli.scenario.splits import split_spec

    return {p: len(split_spec(p, per_type=per_type).entries()) for p in pools}


def checkpoint_record(row: StudyRow) -> dict:
    """The table's information on ``row`` from the checkpoint SAH-Drive loads (and, for a trained
    row, its ``metrics.json``): parameters, size, data, training steps."""
    from sah_cli.planners.diffusion.checkpoint import read_checkpoint, resolve_checkpoint
    from sah_cli.planners.diffusion.model import DiffusionProposalModel, ModelConfig, count_parameters

    path = resolve_checkpoint(row.checkpoint, row.model)
    payload = read_checkpoint(path, row.model)
    mc = payload["model_config"]
    data = payload.get("dataset", {})
    metrics = payload.get("metrics", {})
    pools = list(data.get("pools", []))
    train_logs, val_logs = data.get("train_logs"), data.get("val_logs")
    total_logs = int(train_logs) + int(val_logs) if train_logs is not None and val_logs is not None else None
    steps, wall = math.nan, math.nan
    if row.source in ("trained", "shipped"):
        s = row.settings
        per_epoch = s["steps_per_epoch"] or math.ceil(int(data.get("train_windows", 0)) / int(s["batch_size"]))
        steps = int(s["epochs"]) * per_epoch
    if row.source == "trained" and (row.train_dir / "metrics.json").exists():
        m = json.loads((row.train_dir / "metrics.json").read_text())
        steps, wall = int(m["global_steps"]), float(m["wall_time_s"])
    by_pool = pool_logs(pools, row.settings.get("per_type")) if pools and row.source != "given" else {}
    if by_pool and total_logs is not None and sum(by_pool.values()) == total_logs:
        log_pools = " + ".join(f"{p} {n:,}" for p, n in by_pool.items())
    else:  # a given checkpoint: only its totals are known
        log_pools = f"{'+'.join(pools) or '?'}: {total_logs if total_logs is not None else '?'} logs"
    return {
        "model": row.model, "dataset": data.get("name", row.dataset), "feature_dim": int(mc["feature_dim"]),
        "parameters": count_parameters(DiffusionProposalModel(ModelConfig(**mc))),
        "checkpoint_mb": path.stat().st_size / 1e6, "source": row.source, "checkpoint": str(path),
        "log_pools": log_pools, "logs": total_logs if total_logs is not None else math.nan,
        "train_windows": data.get("train_windows", math.nan), "val_windows": data.get("val_windows", math.nan),
        "windows": (data["train_windows"] + data["val_windows"]) if "train_windows" in data and "val_windows" in data
        else math.nan,
        "steps": steps, "best_step": metrics.get("global_step", math.nan),
        "min_ade": metrics.get("min_ade", math.nan), "train_wall_s": wall,
    }


# --- the table ----------------------------------------------------------------------------------------

def _type_order(summaries: Sequence[pd.DataFrame]) -> list[str]:
    from sah_cli.reports.tables import TYPE_ORDER

    seen: set[str] = set()
    for s in summaries:
        seen |= set(s["scenario_type"]) - {"overall"}
    return [t for t in TYPE_ORDER if t in seen] + sorted(seen - set(TYPE_ORDER))


def study_table(kind: str, records: Sequence[Mapping], summaries: Mapping[str, pd.DataFrame],
                results: Mapping[str, pd.DataFrame], split: str) -> pd.DataFrame:
    """Table 4 (``model-size``) or 5 (``dataset-size``): one row per record, in the given order.

    ``records``: per row ``key`` plus :func:`checkpoint_record`'s fields; ``summaries`` / ``results``:
    per key the summary frame and the results frame of its simulation. Columns:
    :data:`INFO_COLUMNS` of the study, then the overall score (``interPlan`` or the split's name) and
    every scenario type (mean score x100; a type a row lacks is nan).
    """
    from sah_cli.experiments.ablate import overall_label

    check_study(kind)
    overall = overall_label(split)
    types = _type_order([summaries[r["key"]] for r in records])
    rows = []
    for rec in records:
        s = summaries[rec["key"]].set_index("scenario_type")
        res = results[rec["key"]]
        ok = res[res["status"] == "ok"] if len(res) else res
        row = {c: rec.get(c, math.nan) for c in INFO_COLUMNS[kind]}
        row["scenarios"] = int(s.loc["overall", "scenarios"]) if "overall" in s.index else 0
        row["failed"] = int(s.loc["overall", "failed"]) if "overall" in s.index else 0
        row["sim_s_per_scenario"] = float(ok["wall_s"].mean()) if len(ok) else math.nan
        row[overall] = float(s.loc["overall", "score"]) if "overall" in s.index else math.nan
        for t in types:
            row[t] = float(s.loc[t, "score"]) if t in s.index else math.nan
        rows.append(row)
    return pd.DataFrame(rows, columns=[*INFO_COLUMNS[kind], overall, *types])


def score_columns(kind: str, table: pd.DataFrame) -> list[str]:
    return [c for c in table.columns if c not in INFO_COLUMNS[kind]]


def _cell(v, fmt: str = "{:.1f}") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return fmt.format(v)


def study_markdown(kind: str, table: pd.DataFrame) -> str:
    """The paper's layout: Table 4 ``Model | Feature dim | Parameters | Checkpoint (MB) | scores``;
    Table 5 ``Dataset | Windows | Log pools | scores``."""
    scores = score_columns(kind, table)
    if kind == "model-size":
        head = ["Model", "Feature dim", "Parameters", "Checkpoint (MB)"]
    else:
        head = ["Dataset", "Windows", "Log pools"]
    lines = ["| " + " | ".join([*head, *scores]) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)
                                                                        + ["---:"] * len(scores)) + "|"]
    for _, r in table.iterrows():
        if kind == "model-size":
            cells = [str(r["model"]), str(int(r["feature_dim"])), f"{int(r['parameters']):,}",
                     _cell(float(r["checkpoint_mb"]), "{:.2f}")]
        else:
            cells = [str(r["dataset"]), _cell(float(r["windows"]), "{:,.0f}"), str(r["log_pools"])]
        cells += [_cell(float(r[c])) for c in scores]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def settings_text(rows: Sequence[StudyRow], pick: str = "best") -> str:
    """One sentence on the training budget and settings the table's trained / shipped rows used."""
    used = [r for r in rows if r.source in ("trained", "shipped")]
    parts = []
    if used:
        s = used[0].settings
        per_epoch = (f"{s['steps_per_epoch']} steps" if s["steps_per_epoch"]
                     else "one pass over the training windows")
        per_type = "all logs" if s["per_type"] is None else f"{s['per_type']} log(s) per scenario type"
        parts.append(f"Training: train.epochs={s['epochs']} x {per_epoch} per epoch (train.steps_per_epoch="
                     f"{s['steps_per_epoch'] if s['steps_per_epoch'] else 'null'}), batch {s['batch_size']}, "
                     f"lr {s['lr']:g} ({s['lr_schedule']}), seed {s['seed']}, dataset.per_type="
                     f"{'null' if s['per_type'] is None else s['per_type']} ({per_type}); `steps` is the "
                     f"resulting budget per row; SAH-Drive loads the "
                     + ("best epoch by validation minADE." if pick == "best" else "last epoch."))
    src = ", ".join(f"{r.key}: {r.source}" for r in rows)
    parts.append(f"Checkpoints: {src}.")
    return " ".join(parts)


def write_study(out: Path, kind: str, table: pd.DataFrame, split: str, rows: Sequence[StudyRow],
                pending: Sequence[str] = (), pick: str = "best") -> str:
    """Write ``study.csv`` (numeric), ``study.md`` and ``study.png``; return the Markdown table."""
    from sah_cli.reports.tables import write_atomic

    md = study_markdown(kind, table)
    failed = table[table["failed"] > 0]
    label = "model" if kind == "model-size" else "dataset"
    notes = "".join(f"\n{r[label]}: {int(r['failed'])} of {int(r['scenarios'])} scenarios failed (scored 0)."
                    for _, r in failed.iterrows())
    if pending:
        notes += f"\nNot finished yet (rerun with the same --out): {', '.join(pending)}."
    what = "model size" if kind == "model-size" else "training dataset size"
    text = (f"# SAH-Drive {what} ({STUDIES[kind]}): {split}\n\nScores x100 (mean over scenarios; failed "
            f"scenarios count as 0), SAH-Drive with each checkpoint. {settings_text(rows, pick)} Run folders: "
            f"`train/<row>/` and `sim/<row>/` beside this file; every column in study.csv.\n\n{md}{notes}"
            f"{chr(10) if notes else ''}")
    write_atomic(out / "study.csv", lambda p: table.to_csv(p, index=False, float_format="%.4f"))
    write_atomic(out / "study.md", lambda p: p.write_text(text))
    if len(table):
        plot_study(kind, table, split, out / "study.png")
    return md


def plot_study(kind: str, table: pd.DataFrame, split: str, path: Path) -> None:
    """Score against parameters (model-size) or training windows (dataset-size): the overall score
    bold, every scenario type thin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sah_cli.experiments.ablate import overall_label

    xcol, xlabel, label = (("parameters", "parameters", "model") if kind == "model-size"
                           else ("train_windows", "training windows", "dataset"))
    x = table[xcol].astype(float).to_numpy()
    overall = overall_label(split)
    fig, ax = plt.subplots(figsize=(9.5, 4.5))
    for c in score_columns(kind, table):
        if c == overall:
            continue
        ax.plot(x, table[c].astype(float), "o-", lw=1, ms=3, alpha=0.6, label=c)
    ax.plot(x, table[overall].astype(float), "s-", lw=2.5, ms=7, color="black", label=f"{overall} (overall)")
    finite = x[np.isfinite(x)]
    for xi, yi, name in zip(x, table[overall].astype(float), table[label]):
        if np.isfinite(xi) and np.isfinite(yi):  # centred under the point: long names stay inside the margins
            ax.annotate(str(name), (xi, yi), textcoords="offset points", xytext=(0, -16), fontsize=9, ha="center")
    if len(finite) > 1 and np.all(finite > 0) and finite.max() / finite.min() > 3:
        ax.set_xscale("log")
    ax.minorticks_off()
    ax.set_xticks(finite, [f"{v:,.0f}" for v in finite])
    ax.margins(x=0.12)
    ax.set_ylim(-3, 103)  # scores x100
    ax.set_xlabel(xlabel)
    ax.set_ylabel("score")
    ax.set_title(f"SAH-Drive: score vs {xlabel} ({split})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def run_results(run_dir: Path) -> pd.DataFrame:
    path = run_dir / "results.parquet"
    if not path.exists():
        raise SahError(f"{run_dir}: no results.parquet (the row's simulation did not finish)")
    return pd.read_parquet(path)


# --- the driver -----------------------------------------------------------------------------------------

def run_study(kind: str, rows: Sequence[StudyRow], sim_cfgs: Mapping[str, object], out: Path, split: str,
              simulate: Callable[[object], int], train: Callable[[StudyRow], Path],
              say: Callable[[str], None] = print, simulate_stdout=None, pick: str = "best") -> str:
    """For each row: ``train(row)`` when its checkpoint is to be trained (resumes; a finished run
    is skipped inside), then ``simulate(sim_cfgs[row.key])`` (its run folder is ``row.sim_dir``;
    finished scenarios are skipped on a rerun). The table is rewritten after every row.
    Returns the Markdown table."""
    from sah_cli.reports.tables import summary_frame

    out.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    records: list[dict] = []
    summaries: dict[str, pd.DataFrame] = {}
    results: dict[str, pd.DataFrame] = {}
    md = ""
    for i, row in enumerate(rows, 1):
        say(f"[bold]study[/] {kind} row {i}/{len(rows)}: {row.key} (model {row.model}, dataset {row.dataset}, "
            f"checkpoint {row.source}; elapsed {time.monotonic() - start:.0f} s)")
        if row.source == "trained":
            train(row)
        say(f"[bold]study[/] {row.key}: simulating {split} with SAH-Drive -> {row.sim_dir}")
        if simulate_stdout is None:
            rc = simulate(sim_cfgs[row.key])
        else:
            with redirect_stdout(simulate_stdout):
                rc = simulate(sim_cfgs[row.key])
        if rc:
            raise SahError(f"row {row.key}: simulation ended with exit status {rc}")
        results[row.key] = run_results(row.sim_dir)
        summaries[row.key] = summary_frame(results[row.key])
        records.append({"key": row.key, **checkpoint_record(row)})
        table = study_table(kind, records, summaries, results, split)
        md = write_study(out, kind, table, split, rows, pending=[r.key for r in rows[i:]], pick=pick)
        score = float(summaries[row.key]["score"].iloc[-1]) if len(summaries[row.key]) else math.nan
        say(f"[bold]study[/] {row.key}: overall {score:.1f} (elapsed {time.monotonic() - start:.0f} s, "
            f"{len(rows) - i} row(s) left)")
    return md
