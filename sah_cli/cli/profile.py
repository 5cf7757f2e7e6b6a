"""``sah profile``: per-frame planning time of PDM-Closed and SAH-Drive (the paper's Fig. 5).

Composes ``conf/profile.yaml`` once per planner (``planner=<name>``), checks every input (planners,
scenario ids, run folders, thread count, ``--out``) before the first simulation, then hands the
jobs to ``sah_cli.experiments.profile.run_profile``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from sah_cli.types import SahError, config_int


def _as_list(value, key: str) -> list[str]:
    if value is None:
        return []
    if isinstance(value, (str, int)):
        return [str(value)]
    if not isinstance(value, (list, tuple)):
        raise SahError(f"{key} must be a list, e.g. {key}=[a,b]")
    return [str(v) for v in value]


def _planner_key(ov: str) -> str | None:
    """``planner.regulator.n_init`` for ``planner.regulator.n_init=32`` (also ``+``/``++``/``~``); None
    for an override of anything else."""
    key = ov.split("=", 1)[0].lstrip("+~")
    return key if key.startswith("planner.") else None


def compose_jobs(overrides: list[str], compose: Callable[[str, list[str]], DictConfig]):
    """The composed ``conf/profile.yaml``, the trace jobs (planner-major per scenario: each
    scenario's planners run back to back), the run folders' results and notes for profile.md.
    SahError (one line) for any bad input."""
    from sah_cli.cli.simulate import controller_name
    from sah_cli.experiments.profile import HOW_TO_FIND, TraceJob, parse_scenario_id
    from sah_cli.reports.activation import load_runs
    from sah_cli.planners.registry import check_planner

    for ov in overrides:
        if ov.split("=", 1)[0].lstrip("+~") == "planner":
            raise SahError("sah profile compares planners; pick them with profile.planners=[...], not planner=")
    own = [ov for ov in overrides if _planner_key(ov) is None]
    planner_ovs = [ov for ov in overrides if _planner_key(ov) is not None]
    base = compose("profile", own)
    prof = OmegaConf.to_container(base.profile, resolve=True)
    unknown = sorted(set(prof) - {"planners", "scenarios", "runs"})
    if unknown:
        raise SahError(f"unknown key profile.{unknown[0]}; valid: profile.planners, profile.scenarios, profile.runs")
    planners = list(dict.fromkeys(_as_list(prof.get("planners"), "profile.planners")))
    if not planners:
        raise SahError("profile.planners is empty; e.g. profile.planners=[pdm_closed,sah_drive]")
    if base.get("scenario") is not None:
        ids = [str(base.scenario)]
    else:
        ids = list(dict.fromkeys(_as_list(prof.get("scenarios"), "profile.scenarios")))
    if not ids:
        raise SahError(f"no scenario to profile: give profile.scenarios=[ID,...] or scenario=ID; {HOW_TO_FIND}")
    refs = [parse_scenario_id(s) for s in ids]
    threads = config_int(base.threads, "threads", 1)
    if base.max_steps is not None:
        config_int(base.max_steps, "max_steps", 1)

    # a planner.* override goes to the planners that have the key (a new key, +planner.x, to all)
    per_planner: dict[str, DictConfig] = {p: compose("profile", [*own, f"planner={p}"]) for p in planners}
    used: dict[str, list[str]] = {ov: [] for ov in planner_ovs}
    for ov in planner_ovs:
        key = _planner_key(ov)
        for p, cfg in per_planner.items():
            if ov.startswith("+") or OmegaConf.select(cfg, key) is not None:
                used[ov].append(p)
        if not used[ov]:
            raise SahError(f"override {ov}: no profiled planner ({', '.join(planners)}) has {key}")
    notes = [f"`{ov}` applied to {', '.join(ps)}" for ov, ps in used.items()]
    jobs = []
    cfgs = {}
    for p in planners:
        cfg = compose("profile", [*own, f"planner={p}", *[ov for ov in planner_ovs if p in used[ov]]])
        planner = OmegaConf.to_container(cfg.planner, resolve=True)
        check_planner(planner)
        cfgs[p] = (planner, OmegaConf.to_container(cfg.observation, resolve=True), controller_name(cfg))
    for ref in refs:
        for p in planners:
            planner, observation, controller = cfgs[p]
            jobs.append(TraceJob(planner=planner, observation=observation, controller=controller, scenario=ref,
                                 max_steps=None if base.max_steps is None else int(base.max_steps),
                                 seed=int(base.seed), threads=threads))
    runs = load_runs(_as_list(prof.get("runs"), "profile.runs"))
    if base.max_steps is not None:
        notes.append(f"max_steps={int(base.max_steps)}: every scenario stopped after at most that many frames")
    return base, jobs, runs, notes


def run(args, compose) -> int:
    from rich.console import Console

    from sah_cli.cli.main import check_out_dir
    from sah_cli.cli.simulate import default_out
    from sah_cli.experiments.profile import run_profile
    from sah_cli.reports.activation import activation_table
    from sah_cli.scenario.splits import default_cache_dir

    out = Path(args.out if args.out is not None else default_out("profile")).resolve()
    base, jobs, runs, notes = compose_jobs(list(args.overrides), compose)
    check_out_dir(out)
    err = Console(stderr=True)
    # the composed config, with each profiled planner's own (overrides applied) in place of the default one
    doc = OmegaConf.to_container(base, resolve=True)
    doc.pop("planner", None)
    doc["planners"] = {j.name: j.planner for j in jobs}
    cache = Path(base.cache_dir) if base.cache_dir else default_cache_dir()
    md = run_profile(jobs, out, cache, resume=bool(base.resume), activation=activation_table(runs) if runs else None,
                     notes=notes, config_text=OmegaConf.to_yaml(OmegaConf.create(doc)), say=err.print, console=err)
    print(md, end="")
    err.print(f"profile in {out / 'profile.md'}, {out / 'profile.csv'} and {out / 'profile.png'}")
    return 0
