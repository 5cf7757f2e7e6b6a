"""``sah report RUN_DIR... [key=value ...]``: the paper's Tables 1 and 2 from run folders.

The positional arguments hold both the run folders and the Hydra overrides of ``conf/report.yaml``:
an item with ``=`` that is not an existing path is an override, every other item a run folder. The
work is done by ``sah_cli.reports`` (``runs``: folders -> comparable result sets; ``report``: the
tables, Markdown and plots).
"""

from __future__ import annotations

import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from sah_cli.types import SahError, config_int


def split_arguments(items: list[str]) -> tuple[list[Path], list[str]]:
    """``(run folders, overrides)`` from the positional arguments."""
    runs: list[Path] = []
    overrides: list[str] = []
    for item in items:
        if "=" in item and not os.path.lexists(item):
            overrides.append(item)
        else:
            runs.append(Path(item))
    return runs, overrides


def settings(cfg: DictConfig):
    """The report settings from the composed config; SahError for a bad value."""
    from sah_cli.reports.report import Settings
    from sah_cli.reports.stats import check_bootstrap

    rep = OmegaConf.to_container(cfg.report, resolve=True)
    resamples, confidence = check_bootstrap(rep.get("bootstrap"), "report.bootstrap")
    seed = config_int(cfg.seed, "seed")
    tables = rep.get("tables")
    tables = [tables] if isinstance(tables, (int, str)) else list(tables or [])
    try:
        tables = sorted({int(t) for t in tables})
    except (TypeError, ValueError):
        raise SahError(f"report.tables must list 1 and/or 2, got {rep.get('tables')}") from None
    if not tables or any(t not in (1, 2) for t in tables):
        raise SahError(f"report.tables must list 1 and/or 2, got {rep.get('tables')}")
    return Settings(resamples=resamples, confidence=confidence, seed=seed), tables, bool(rep.get("plots", True))


def run(args, compose) -> int:
    from rich.console import Console
    from rich.markup import escape
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    from sah_cli.cli.main import check_out_dir
    from sah_cli.cli.simulate import default_out
    from sah_cli.reports.paper import load_paper_figures
    from sah_cli.reports.report import build_report, write_report
    from sah_cli.reports.runs import collect, discover, load_run

    paths, overrides = split_arguments(list(args.overrides))
    cfg = compose("report", overrides)
    s, tables, plots = settings(cfg)
    out = Path(args.out if args.out is not None else default_out("report")).resolve()
    check_out_dir(out)
    runs, notes = discover(paths)
    paper = load_paper_figures()
    err = Console(stderr=True)
    parts = []
    with Progress(TextColumn("[bold]report[/] reading {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=True,
                  disable=not err.is_terminal) as bar:
        job = bar.add_task("run folders", total=len(runs))
        for r in runs:
            bar.update(job, description=escape(str(r)))
            parts += load_run(r)
            bar.advance(job)
    coll = collect(parts, notes)
    rep = build_report(coll, paper, s, tables)
    for note in coll.notes:
        err.print(f"[yellow]warning:[/] {escape(note)}", soft_wrap=True, highlight=False)
    md = write_report(out, rep, s, plots=plots, say=lambda m: err.print(f"[bold]report[/] {m}"))
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    print(md, end="")
    err.print(f"report in {out / 'report.md'} ({len(runs)} run folder(s), {len(coll.notes)} flag(s))")
    return 0

