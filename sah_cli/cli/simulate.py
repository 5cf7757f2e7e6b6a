"""``sah simulate``: run every scenario of a split with a planner; write results and a summary."""

from __future__ import annotations

import datetime as _dt
import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from sah_cli.types import SahError, config_int


def default_out(command: str) -> Path:
    return Path("outputs") / command / _dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")


def validate_run_config(cfg: DictConfig) -> None:
    if cfg.max_steps is not None:
        config_int(cfg.max_steps, "max_steps", 1)
    if cfg.split.limit is not None:
        config_int(cfg.split.limit, "split.limit", 1)
    config_int(cfg.seed, "seed")
    from sah_cli.experiments.runner import check_observation, check_worker

    check_worker(OmegaConf.to_container(cfg.worker, resolve=True))  # a dead Ray address fails before generation
    check_observation(OmegaConf.to_container(cfg.observation, resolve=True))
    if cfg.worker.get("workers") is not None:
        config_int(cfg.worker.workers, "worker.workers", 1)


def controller_name(cfg: DictConfig) -> str:
    """The controller of the run: ``auto`` is the planner's own (SAH-Drive: command_replay)."""
    from sah_cli.planners.registry import default_controller
    from sah_cli.sim.controllers import CONTROLLERS

    from sah_cli.planners.registry import stores_commands

    planner = OmegaConf.to_container(cfg.planner, resolve=True)
    name = cfg.controller.name
    if name == "auto":
        name = default_controller(planner)
    if name not in CONTROLLERS:
        raise SahError(f"unknown controller '{name}'; valid: auto, {', '.join(CONTROLLERS)}")
    if name == "command_replay" and not stores_commands(planner):
        raise SahError(f"controller=command_replay plays the commands a planner stores, and planner "
                       f"{planner.get('name')} stores none; use controller=two_stage (or auto)")
    return name


def build_tasks(cfg: DictConfig, rows: list[dict], cache: Path) -> list:
    from sah_cli.experiments.runner import Task, config_hash
    from sah_cli.scenario.splits import cache_file
    from sah_cli.sim.observations import AGENTS_VERSION

    planner = OmegaConf.to_container(cfg.planner, resolve=True)
    observation = OmegaConf.to_container(cfg.observation, resolve=True)
    controller = controller_name(cfg)
    key = {"planner": planner, "observation": observation, "controller": controller,
           "max_steps": cfg.max_steps, "seed": cfg.seed, "logs": bool(cfg.logs), "viz": bool(cfg.viz),
           "agents": AGENTS_VERSION}
    if isinstance(planner.get("model"), dict):
        from sah_cli.planners.diffusion.checkpoint import weights_key

        # the weights' content, not only their path: a checkpoint retrained in place changes the rows
        key.update(weights_key(planner))
    out = Path(cfg.out)
    # the scenario's content digest is part of the key: a row simulated on a scenario that has
    # since been regenerated differently (another generator version) is not reused on resume
    return [Task(scenario_id=r["id"], scenario_type=r["type"], scenario_file=str(cache_file(cache, r["id"])),
                 split=cfg.split.name, planner=planner, observation=observation, controller=controller,
                 config_hash=config_hash({**key, "scenario": r.get("digest")}),
                 logs_dir=str(out / "logs") if cfg.logs else None,
                 viz_dir=str(out / "viz") if cfg.viz else None,
                 max_steps=cfg.max_steps, seed=int(cfg.seed)) for r in rows]


def run_simulate(cfg: DictConfig) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from sah_cli.experiments.runner import collect_rows, result_columns, run_tasks
    from sah_cli.planners.registry import check_planner
    from sah_cli.reports.tables import markdown_table, write_results, write_summary
    from sah_cli.experiments.mining import split_rows
    from sah_cli.scenario.recipes import GENERATOR_VERSION
    from sah_cli.scenario.splits import REAL, default_cache_dir, real_split_rows, select_rows, split_spec

    validate_run_config(cfg)
    check_planner(OmegaConf.to_container(cfg.planner, resolve=True))
    controller = controller_name(cfg)
    real = cfg.split.name in REAL
    spec = None if real else split_spec(cfg.split.name, per_type=cfg.split.per_type, types=cfg.split.get("types"))
    if spec is not None and spec.kind == "training":
        raise SahError(f"split '{spec.name}' is a training log pool; simulate a benchmark split "
                       "(interplan, val14, test14-random, test14-hard, av2)")
    split_name = cfg.split.name
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    # the generator version is part of what a run was made on (sah report flags runs that differ)
    version = "" if real else f"generator_version: {GENERATOR_VERSION}\n"
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg) + version)
    log = logging.getLogger("sah.simulate")
    log.handlers.clear()
    handler = logging.FileHandler(out / "simulate.log")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.info("split=%s planner=%s observation=%s controller=%s worker=%s", split_name, cfg.planner.name,
             cfg.observation.name, controller, cfg.worker.name)

    err = Console(stderr=True)
    cache = Path(cfg.cache_dir) if cfg.cache_dir else default_cache_dir()
    load_errors: list[tuple[str, str]] = []
    if real:
        rows, load_errors = real_split_rows(split_name, cfg.split.get("root"), cache, cfg.split.get("speed_limit"))
        for folder, msg in load_errors:
            log.warning("%s not loaded: %s", folder, msg)
            err.print(f"[yellow]skipped[/] {folder}: {msg}")
    else:
        with Progress(TextColumn(f"generating {spec.name}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                      console=err, transient=True) as bar:
            gen = bar.add_task("gen", total=len(spec.entries()))
            rows = split_rows(spec, cache, cfg.split,
                              progress=lambda _stage, d, t: bar.update(gen, completed=d, total=t))
    rows = select_rows(rows, cfg.split.limit, None)
    tasks = build_tasks(cfg, rows, cache)
    columns = result_columns()
    scores: list[float] = []
    # a log folder that cannot be read is a failed row of its own (the other logs still run)
    unread = [{**{c: float("nan") for c in columns}, "scenario_id": f"{split_name}/{Path(folder).name}",
               "scenario_type": split_name, "split": split_name, "town": "", "planner": cfg.planner.name,
               "observation": cfg.observation.name, "controller": controller, "status": "failed",
               "error": msg, "planner_calls": 0, "steps": 0} for folder, msg in load_errors]
    if not tasks and not unread:
        raise SahError(f"split {split_name}: no scenarios to simulate")

    with Progress(TextColumn("[bold]simulate[/] {task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("score {task.fields[score]}"), TimeElapsedColumn(), console=err) as bar:
        job = bar.add_task(f"{split_name} {cfg.planner.name}", total=len(tasks), score="-")

        def progress(row, done, total):
            if row is not None:
                scores.append(row["score"] if row["status"] == "ok" else 0.0)
                if row["status"] != "ok":
                    log.warning("%s failed: %s", row["scenario_id"], row["error"])
                else:
                    log.info("%s score %.1f", row["scenario_id"], row["score"])
                fallbacks = row.get("rule_fallbacks")
                if fallbacks == fallbacks and fallbacks:  # not nan, not 0
                    log.warning("%s: %d learning step(s) had no usable diffusion proposal (%s non-finite samples "
                                "dropped); the rule trajectory was used", row["scenario_id"], int(fallbacks),
                                row.get("dropped_samples"))
            bar.update(job, completed=done, total=total,
                       score=f"{sum(scores) / len(scores):.1f}" if scores else "-")

        try:
            results = run_tasks(tasks, out, OmegaConf.to_container(cfg.worker, resolve=True),
                                resume=bool(cfg.resume), progress=progress)
        except KeyboardInterrupt:
            done = collect_rows(out, tasks)
            if done:
                df = write_results(out, done + unread, columns)
                write_summary(out, df, f"{split_name} / {cfg.planner.name} (partial: {len(done)} of {len(tasks)})")
            log.warning("interrupted after %d of %d scenarios", len(done), len(tasks))
            err.print(f"interrupted: {len(done)} of {len(tasks)} scenarios kept in {out} (re-run to finish)")
            raise
    df = write_results(out, results + unread, columns)
    summ = write_summary(out, df, f"{split_name} / {cfg.planner.name} / {df['observation'].iloc[0]}"
                         if len(df) else split_name)
    failed = int((df["status"] != "ok").sum())
    log.info("finished: %d scenarios, %d failed, overall %.2f", len(df), failed,
             float(summ["score"].iloc[-1]) if len(summ) else float("nan"))
    print(markdown_table(summ), end="")
    err.print(f"results in {out}  ({len(df)} scenarios, {failed} failed)")
    if failed:
        first = df[df["status"] != "ok"].iloc[0]
        err.print(f"[yellow]warning:[/] {failed} scenario(s) failed, e.g. {first['scenario_id']}: {first['error']}")
    return 0
