"""``sah scenarios``: list a split (rich table or CSV) and render its scenarios as PNGs."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

from omegaconf import DictConfig

from sah_cli.types import SahError

CSV_COLUMNS = ("id", "type", "town", "duration_s", "num_agents", "digest")


def run_scenarios(cfg: DictConfig) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from sah_cli.scenario.splits import REAL, default_cache_dir, ensure_split, real_split_rows, select_rows, split_spec

    if cfg.format not in ("table", "csv"):
        raise SahError(f"format must be table or csv, got '{cfg.format}'")
    select_rows([], cfg.split.limit, cfg.per_type)  # validates the limits before any generation
    cache = Path(cfg.cache_dir) if cfg.cache_dir else None
    err = Console(stderr=True)
    if cfg.split.name in REAL:
        rows, errors = real_split_rows(cfg.split.name, cfg.split.get("root"), cache or default_cache_dir(),
                                       cfg.split.get("speed_limit"))
        for folder, msg in errors:
            err.print(f"[yellow]skipped[/] {folder}: {msg}")
        if not rows:
            raise SahError(f"split {cfg.split.name}: no loadable log under {cfg.split.get('root') or 'the sample'}")
    else:
        spec = split_spec(cfg.split.name, per_type=cfg.split.per_type)
        with Progress(TextColumn(f"generating {spec.name}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=err, transient=True) as bar:
            task = bar.add_task("gen", total=len(spec.entries()))
            rows = ensure_split(spec, cache, workers=cfg.workers,
                                progress=lambda done, total: bar.update(task, completed=done, total=total))
    rows = select_rows(rows, cfg.split.limit, cfg.per_type)
    if cfg.format == "csv":
        w = csv.DictWriter(sys.stdout, fieldnames=CSV_COLUMNS, lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in CSV_COLUMNS})
    else:
        from rich.table import Table

        table = Table(title=f"{cfg.split.name}: {len(rows)} scenarios")
        for col in CSV_COLUMNS:
            table.add_column(col, justify="right" if col in ("duration_s", "num_agents") else "left")
        for r in rows:
            table.add_row(*(str(r[k]) for k in CSV_COLUMNS))
        Console().print(table)
    if cfg.render:
        _render(rows, cache, Path(cfg.render), err)
    return 0


def _render(rows: list[dict], cache, out: Path, console) -> None:
    from rich.progress import track

    from sah_cli.scenario.io import load_scenario
    from sah_cli.scenario.render import render_scenario
    from sah_cli.scenario.splits import cache_file, default_cache_dir

    cache = cache or default_cache_dir()
    out.mkdir(parents=True, exist_ok=True)
    for r in track(rows, description=f"rendering to {out}", console=console, transient=True):
        sc = load_scenario(cache_file(cache, r["id"]))
        render_scenario(sc, out / (r["id"].replace("/", "__") + ".png"))
    console.print(f"wrote {len(rows)} PNGs to {out}")
