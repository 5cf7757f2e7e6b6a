"""``sah scenarios``: list a split (rich table or CSV) and render its scenarios as PNGs."""

from __future__ import annotations

import csv
import sys
from contextlib import contextmanager
from pathlib import Path

from omegaconf import DictConfig

from sah_cli.types import SahError

CSV_COLUMNS = ("id", "type", "town", "duration_s", "num_agents", "digest")


def run_scenarios(cfg: DictConfig) -> int:
    from rich.console import Console

    from sah_cli.experiments.mining import default_list_path, mine, mined_options, split_rows
    from sah_cli.scenario.splits import REAL, default_cache_dir, real_split_rows, select_rows, split_spec

    if cfg.format not in ("table", "csv"):
        raise SahError(f"format must be table or csv, got '{cfg.format}'")
    select_rows([], cfg.split.limit, cfg.per_type)  # validates the limits before any generation
    cache = Path(cfg.cache_dir) if cfg.cache_dir else None
    err = Console(stderr=True)
    mining = bool(cfg.get("mine", False))
    if mining and cfg.split.name != "test14-hard":
        raise SahError(f"mine=true re-mines test14-hard; split {cfg.split.name} is not mined")
    if mining:
        opts = mined_options(cfg.split)
        types = tuple(cfg.split.types) if cfg.split.get("types") else split_spec("test14-hard").types
        with _bar(err) as (bar, progress):
            data = mine(cache or default_cache_dir(), opts["list_path"], types=types,
                        pool_per_type=opts["pool_per_type"], keep_per_type=opts["keep_per_type"],
                        workers=cfg.workers, progress=progress)
        err.print(f"mined test14-hard: {len(data['scenarios'])} of {opts['pool_per_type'] * len(types)} pool "
                  f"scenarios kept, list written to {opts['list_path'] or default_list_path()}")
    if cfg.split.name in REAL:
        rows, errors = real_split_rows(cfg.split.name, cfg.split.get("root"), cache or default_cache_dir(),
                                       cfg.split.get("speed_limit"))
        for folder, msg in errors:
            err.print(f"[yellow]skipped[/] {folder}: {msg}")
        if not rows:
            raise SahError(f"split {cfg.split.name}: no loadable log under {cfg.split.get('root') or 'the sample'}")
    else:
        spec = split_spec(cfg.split.name, per_type=cfg.split.per_type, types=cfg.split.get("types"))
        with _bar(err) as (_, progress):
            rows = split_rows(spec, cache or default_cache_dir(), cfg.split, workers=cfg.workers, progress=progress)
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


@contextmanager
def _bar(console):
    """A rich progress bar on stderr, one line per stage; yields (bar, progress(stage, done, total))."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        stages: dict[str, int] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in stages:
                stages[stage] = bar.add_task(stage, total=total)
            bar.update(stages[stage], completed=done, total=total)

        yield bar, progress


def _render(rows: list[dict], cache, out: Path, console) -> None:
    from rich.progress import track

    from sah_cli.scenario.io import load_scenario
    from sah_cli.scenario.birdseye import render_scenario
    from sah_cli.scenario.splits import cache_file, default_cache_dir

    cache = cache or default_cache_dir()
    out.mkdir(parents=True, exist_ok=True)
    for r in track(rows, description=f"rendering to {out}", console=console, transient=True):
        sc = load_scenario(cache_file(cache, r["id"]))
        render_scenario(sc, out / (r["id"].replace("/", "__") + ".png"))
    console.print(f"wrote {len(rows)} PNGs to {out}")
