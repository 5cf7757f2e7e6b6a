"""Mining ``test14-hard`` as PlanTF did: run PDM-Closed (non-reactive) on the 14 x 100 candidate
pool and keep, per type, the scenarios it scores worst.

The result is cached next to the pool (``<cache>/test14-hard/index.json``) together with the
generator version and a hash of the planner configuration; it is mined again only when either
changes. The per-scenario simulation rows are kept in ``<cache>/test14-hard/mining-<hash>/`` so an
interrupted mining resumes where it stopped. Ties in score are broken by scenario id, so the
selection is deterministic.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from sah_cli.scenario.recipes import GENERATOR_VERSION
from sah_cli.types import SahError

MINED_NAME = "test14-hard"
POOL_NAME = "test14-hard-pool"
KEEP_PER_TYPE = 20
MINING_VERSION = "mine-1"


def mining_planner_config() -> dict:
    """The PDM-Closed configuration used for mining (the packaged ``conf/planner/pdm_closed.yaml``)."""
    from omegaconf import OmegaConf

    from sah_cli.confdir import conf_dir

    path = conf_dir() / "planner" / "pdm_closed.yaml"
    if not path.exists():
        raise SahError("test14-hard is mined with PDM-Closed, whose config (conf/planner/pdm_closed.yaml) is missing")
    cfg = OmegaConf.to_container(OmegaConf.load(path), resolve=True)
    scorer = cfg.get("scorer")
    if isinstance(scorer, str):  # inline the named scorer, so that its values enter the cache key
        cfg["scorer"] = OmegaConf.to_container(OmegaConf.load(conf_dir() / "scorer" / f"{scorer}.yaml"), resolve=True)
    return cfg


def select_hardest(rows: list[dict], keep: int = KEEP_PER_TYPE) -> list[dict]:
    """Per scenario type, the ``keep`` rows with the lowest score (failed runs count as 0; ties by id)."""
    by_type: dict[str, list[dict]] = {}
    for r in rows:
        by_type.setdefault(r["scenario_type"], []).append(r)
    out = []
    for t in sorted(by_type):
        ranked = sorted(by_type[t], key=lambda r: (r["score"] if r["status"] == "ok" else 0.0, r["scenario_id"]))
        out += ranked[:keep]
    return out


def ensure_mined(cache: Path, per_type: int = KEEP_PER_TYPE, workers: int | None = None,
                 progress: Callable[[str, int, int], None] | None = None) -> list[dict]:
    """The listing rows (pool scenarios) of ``test14-hard``, mining them first when needed.

    ``progress(stage, done, total)`` reports the pool generation and the mining simulations.
    """
    from sah_cli.experiments.runner import Task, config_hash, run_tasks
    from sah_cli.scenario.splits import cache_file, ensure_split, split_spec

    planner = mining_planner_config()
    key = {"planner": planner, "observation": "nonreactive", "controller": "two_stage",
           "generator": GENERATOR_VERSION, "mining": MINING_VERSION}
    h = config_hash(key)
    folder = cache / MINED_NAME
    index = folder / "index.json"
    gen_progress = (lambda d, t: progress("generating test14-hard-pool", d, t)) if progress else None
    pool_rows = ensure_split(split_spec(POOL_NAME), cache, workers=workers, progress=gen_progress)
    by_id = {r["id"]: r for r in pool_rows}
    try:
        data = json.loads(index.read_text())
    except (OSError, ValueError):
        data = None
    if data is not None and data.get("key") == h and all(i in by_id for i in data["ids"]):
        chosen = data["ids"]
    else:
        tasks = [Task(scenario_id=r["id"], scenario_type=r["type"], scenario_file=str(cache_file(cache, r["id"])),
                      split=POOL_NAME, planner=planner, observation={"name": "nonreactive"}, controller="two_stage",
                      config_hash=h) for r in pool_rows]
        worker = {"name": "process", "workers": workers}
        rows = run_tasks(tasks, folder / f"mining-{h}", worker,
                         progress=(lambda row, d, t: progress("mining test14-hard (PDM-Closed)", d, t))
                         if progress else None)
        failed = [r for r in rows if r["status"] != "ok"]
        if len(failed) > len(rows) // 10:
            raise SahError(f"mining test14-hard: {len(failed)} of {len(rows)} PDM-Closed runs failed "
                           f"(first: {failed[0]['scenario_id']}: {failed[0]['error']})")
        chosen = [r["scenario_id"] for r in select_hardest(rows, KEEP_PER_TYPE)]
        scores = {r["scenario_id"]: r["score"] for r in rows}
        folder.mkdir(parents=True, exist_ok=True)
        tmp = index.with_suffix(".tmp")
        tmp.write_text(json.dumps({"key": h, "generator_version": GENERATOR_VERSION, "mining_version": MINING_VERSION,
                                   "planner": planner, "ids": chosen,
                                   "scores": {i: scores[i] for i in chosen}}, indent=1, default=str))
        os.replace(tmp, index)
    # keep the per-type order of the pool, and at most per_type of each type
    from sah_cli.types import NUPLAN_TYPES

    out = []
    for t in NUPLAN_TYPES:
        ids = [i for i in chosen if by_id[i]["type"] == t][:per_type]
        out += [by_id[i] for i in sorted(ids)]
    return out
