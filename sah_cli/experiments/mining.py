"""test14-hard: the list of pool scenarios that PDM-Closed scores worst, shipped with the package.

Mining is PlanTF's recipe: run PDM-Closed (non-reactive, two-stage controller) on the 14 x 100
candidate pool (``test14-hard-pool``) and keep, per type, the ``keep_per_type`` scenarios it scores
worst (failed runs count as 0; ties broken by scenario id, so the selection is deterministic).

That takes about 45 minutes on 2 cores, so it is done once and the result ships as package data
(``sah_cli/data/test14_hard.json``, like nuPlan's scenario-token lists): the scenario ids and
digests, the generator version, the hash of the PDM-Closed configuration that mined it, the mining
version and the pool / keep sizes. ``--split test14-hard`` generates only the listed scenarios and
checks each digest; a list that does not match the current generator or mining configuration is
a one-line error naming the command that re-mines it (``sah scenarios --split test14-hard
--mine``), never a silently different split.

This module composes the split for the CLI (:func:`split_rows`): the scenario stage below knows
nothing of mining. Mining keeps its per-scenario simulation rows in
``<cache>/test14-hard/mining-<hash>/``, keyed by each scenario's digest, so an interrupted mining
resumes where it stopped and a re-mine after a generator change simulates only the scenarios that
changed.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

from sah_cli.scenario.recipes import GENERATOR_VERSION
from sah_cli.types import NUPLAN_TYPES, SahError

MINED_NAME = "test14-hard"
POOL_NAME = "test14-hard-pool"
POOL_PER_TYPE = 100
KEEP_PER_TYPE = 20
MINING_VERSION = "mine-2"
MINER_OBSERVATION = "nonreactive"
MINER_CONTROLLER = "two_stage"
LIST_KEYS = ("split", "pool", "pool_per_type", "keep_per_type", "types", "generator_version", "mining_version",
             "miner", "miner_config_hash", "scenarios")

Progress = Callable[[str, int, int], None]


def default_list_path() -> Path:
    """The shipped list: ``sah_cli/data/test14_hard.json``."""
    import sah_cli.data

    return Path(sah_cli.data.__file__).resolve().parent / "test14_hard.json"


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


def miner_config_hash(planner: dict | None = None) -> str:
    """The hash a mined list records (``miner_config_hash``) and is checked against: the PDM-Closed
    config, the observation, the controller and the generator version (the simulation rows are
    keyed by :func:`mining_rows_hash`, without the generator version)."""
    from sah_cli.experiments.runner import config_hash

    return config_hash({"planner": planner if planner is not None else mining_planner_config(),
                        "observation": MINER_OBSERVATION, "controller": MINER_CONTROLLER,
                        "generator": GENERATOR_VERSION})


def mining_rows_hash(planner: dict | None = None) -> str:
    """Hash of what changes a mining simulation row besides the scenario, whose digest is in each
    row's key (:func:`config_key`): the PDM-Closed config, the observation, the controller and the
    town generator version (the digest covers a map's centerlines, not its other layers).

    The scenario generator's version is not in it: after a generator change a re-mine simulates
    only the pool scenarios whose digest changed, as ``sah simulate`` resumes its run folders."""
    from sah_cli.experiments.runner import config_hash
    from sah_cli.map.towns import TOWN_GENERATOR_VERSION

    return config_hash({"planner": planner if planner is not None else mining_planner_config(),
                        "observation": MINER_OBSERVATION, "controller": MINER_CONTROLLER,
                        "towns": TOWN_GENERATOR_VERSION})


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


# ---------------------------------------------------------------------------- the list on disk
def remine_command(list_path: Path | None, pool_per_type: int, keep_per_type: int) -> str:
    """The command line that (re-)mines this list."""
    cmd = "sah scenarios --split test14-hard --mine"
    if pool_per_type != POOL_PER_TYPE:
        cmd += f" split.pool_per_type={pool_per_type}"
    if keep_per_type != KEEP_PER_TYPE:
        cmd += f" split.keep_per_type={keep_per_type}"
    if list_path is not None and Path(list_path).resolve() != default_list_path():
        cmd += f" split.list={list_path}"
    return cmd


def read_list(path: Path, mine_cmd: str | None = None) -> dict:
    """Read a mined list (no checks against the current generator; see :func:`check_list`).
    ``mine_cmd``: the command named when there is no list.

    Raises:
        SahError: missing, unreadable or malformed file.
    """
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SahError(f"test14-hard: no mined list at {path}; mine it: "
                       f"{mine_cmd or remine_command(path, POOL_PER_TYPE, KEEP_PER_TYPE)}") from None
    except (OSError, ValueError) as exc:
        raise SahError(f"test14-hard: cannot read the mined list {path} ({exc})") from None
    missing = [k for k in LIST_KEYS if not isinstance(data, dict) or k not in data]
    if missing:
        raise SahError(f"test14-hard: the mined list {path} lacks {', '.join(missing)}")
    if not all(isinstance(s, dict) and {"id", "type", "digest"} <= s.keys() for s in data["scenarios"]):
        raise SahError(f"test14-hard: the mined list {path} has a scenario entry without id, type and digest")
    return data


def check_list(data: dict, path: Path, pool_per_type: int, keep_per_type: int, types: tuple[str, ...],
               planner: dict | None = None) -> None:
    """Raise a one-line SahError (naming the re-mine command) when the list ``data`` was not mined
    by the current generator / mining configuration, or does not cover ``types``."""
    fix = f"re-mine it: {remine_command(path, pool_per_type, keep_per_type)}"
    checks = (
        ("generator", data["generator_version"], GENERATOR_VERSION),
        ("mining version", data["mining_version"], MINING_VERSION),
        ("PDM-Closed config hash", data["miner_config_hash"], miner_config_hash(planner)),
        ("pool size per type", data["pool_per_type"], pool_per_type),
        ("scenarios kept per type", data["keep_per_type"], keep_per_type),
    )
    for what, listed, now in checks:
        if listed != now:
            raise SahError(f"test14-hard: the mined list {path} was made with {what} {listed}, "
                           f"the current one is {now}; {fix}")
    absent = [t for t in types if t not in data["types"]]
    if absent:
        raise SahError(f"test14-hard: the mined list {path} has no {', '.join(absent)} scenarios; {fix}")


def write_list(path: Path, data: dict) -> None:
    """Write a mined list atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


# ---------------------------------------------------------------------------- composing the split
def listed_rows(cache: Path, list_path: Path | None = None, per_type: int = KEEP_PER_TYPE,
                types: tuple[str, ...] = NUPLAN_TYPES, pool_per_type: int = POOL_PER_TYPE,
                keep_per_type: int = KEEP_PER_TYPE, workers: int | None = None,
                progress: Progress | None = None) -> list[dict]:
    """The listing rows of test14-hard from the mined list: at most ``per_type`` of each of
    ``types`` (in type order, ids sorted), generating only those scenarios.

    Raises:
        SahError: list missing / malformed / from another generator or mining config, or a
            generated scenario whose digest differs from the listed one.
    """
    from sah_cli.scenario.splits import ensure_entries, pool_entries

    path = Path(list_path) if list_path is not None else default_list_path()
    data = read_list(path, remine_command(path, pool_per_type, keep_per_type))
    check_list(data, path, pool_per_type, keep_per_type, types)
    chosen = []
    for t in types:
        chosen += sorted((s for s in data["scenarios"] if s["type"] == t), key=lambda s: s["id"])[:per_type]
    entries = pool_entries(POOL_NAME, [s["id"] for s in chosen], per_type=pool_per_type)
    gen = (lambda d, t: progress(f"generating {MINED_NAME}", d, t)) if progress else None
    rows = ensure_entries(POOL_NAME, entries, cache, workers=workers, progress=gen)
    for s, r in zip(chosen, rows):
        if r["digest"] != s["digest"]:
            raise SahError(f"test14-hard: scenario {s['id']} generates with digest {r['digest']}, the mined list "
                           f"{path} has {s['digest']} (the generator changed without a version bump); "
                           f"re-mine it: {remine_command(path, pool_per_type, keep_per_type)}")
    return rows


def mine(cache: Path, list_path: Path | None = None, types: tuple[str, ...] = NUPLAN_TYPES,
         pool_per_type: int = POOL_PER_TYPE, keep_per_type: int = KEEP_PER_TYPE, workers: int | None = None,
         progress: Progress | None = None) -> dict:
    """Mine test14-hard from scratch (resuming stored mining rows) and write the list to
    ``list_path`` (default: the shipped one). Generation and simulation use ``workers``
    processes (default: every available core). Returns the written list.

    ``progress(stage, done, total)`` reports the pool generation and the mining simulations.
    """
    from sah_cli.experiments.runner import Task, run_tasks
    from sah_cli.scenario.splits import cache_file, ensure_entries, split_spec

    if keep_per_type < 1 or keep_per_type > pool_per_type:
        raise SahError(f"test14-hard: keep_per_type must be between 1 and pool_per_type ({pool_per_type}), "
                       f"got {keep_per_type}")
    path = Path(list_path) if list_path is not None else default_list_path()
    planner = mining_planner_config()
    h, hr = miner_config_hash(planner), mining_rows_hash(planner)
    pool = split_spec(POOL_NAME, per_type=pool_per_type, types=types)
    gen = (lambda d, t: progress(f"generating {POOL_NAME}", d, t)) if progress else None
    pool_rows = ensure_entries(POOL_NAME, pool.entries(), cache, workers=workers, progress=gen)
    tasks = [Task(scenario_id=r["id"], scenario_type=r["type"], scenario_file=str(cache_file(cache, r["id"])),
                  split=POOL_NAME, planner=planner, observation={"name": MINER_OBSERVATION},
                  controller=MINER_CONTROLLER, config_hash=config_key(hr, r["digest"])) for r in pool_rows]
    rows = run_tasks(tasks, mining_rows_dir(cache, planner), {"name": "process", "workers": workers},
                     progress=(lambda row, d, t: progress("mining test14-hard (PDM-Closed)", d, t))
                     if progress else None)
    failed = [r for r in rows if r["status"] != "ok"]
    if len(failed) > len(rows) // 10:
        raise SahError(f"mining test14-hard: {len(failed)} of {len(rows)} PDM-Closed runs failed "
                       f"(first: {failed[0]['scenario_id']}: {failed[0]['error']})")
    by_id = {r["id"]: r for r in pool_rows}
    chosen = select_hardest(rows, keep_per_type)
    data = {"split": MINED_NAME, "pool": POOL_NAME, "pool_per_type": pool_per_type, "keep_per_type": keep_per_type,
            "types": list(types), "generator_version": GENERATOR_VERSION, "mining_version": MINING_VERSION,
            "miner": {"planner": "pdm_closed", "observation": MINER_OBSERVATION, "controller": MINER_CONTROLLER},
            "miner_config_hash": h,
            "scenarios": [{"id": r["scenario_id"], "type": r["scenario_type"],
                           "digest": by_id[r["scenario_id"]]["digest"],
                           "score": r["score"] if r["status"] == "ok" else 0.0, "status": r["status"]}
                          for r in sorted(chosen, key=lambda r: (types.index(r["scenario_type"]), r["scenario_id"]))]}
    write_list(path, data)
    return data


def mining_rows_dir(cache: Path, planner: dict | None = None) -> Path:
    """Where mining keeps its simulation rows: ``<cache>/test14-hard/mining-<rows hash>/``."""
    return Path(cache) / MINED_NAME / f"mining-{mining_rows_hash(planner)}"


def config_key(miner_hash: str, digest: str) -> str:
    """The row key of one mining simulation: the rows hash (:func:`mining_rows_hash`) and the
    scenario's digest."""
    from sah_cli.experiments.runner import config_hash

    return config_hash({"miner": miner_hash, "scenario": digest})


def split_rows(spec, cache: Path, split_cfg=None, workers: int | None = None,
               progress: Progress | None = None) -> list[dict]:
    """The listing rows of a benchmark split, as ``sah scenarios`` and ``sah simulate`` compose it:
    a mined split from its list (:func:`listed_rows`), any other from the scenario stage.

    ``split_cfg``: the composed ``split`` config (``list``, ``pool_per_type``, ``keep_per_type``
    of test14-hard); ``progress(stage, done, total)``.
    """
    from sah_cli.scenario.splits import ensure_split

    if spec.kind != "mined":
        gen = (lambda d, t: progress(f"generating {spec.name}", d, t)) if progress else None
        return ensure_split(spec, cache, workers=workers, progress=gen)
    opts = mined_options(split_cfg)
    return listed_rows(cache, opts["list_path"], per_type=spec.per_type, types=spec.types,
                       pool_per_type=opts["pool_per_type"], keep_per_type=opts["keep_per_type"],
                       workers=workers, progress=progress)


def mined_options(split_cfg) -> dict:
    """``list_path`` / ``pool_per_type`` / ``keep_per_type`` from the composed split config."""
    get = split_cfg.get if split_cfg is not None else (lambda _k, d=None: d)
    opts = {"list_path": Path(get("list")) if get("list") else None,
            "pool_per_type": get("pool_per_type", POOL_PER_TYPE), "keep_per_type": get("keep_per_type", KEEP_PER_TYPE)}
    for k in ("pool_per_type", "keep_per_type"):
        if not isinstance(opts[k], int) or isinstance(opts[k], bool) or opts[k] < 1:
            raise SahError(f"split.{k} must be an integer >= 1, got {opts[k]!r}")
    return opts
