"""Splits: which scenarios (type, seed) make up a benchmark split, generation in a process pool,
and the on-disk cache (one MCAP per scenario, plus an index with the listing columns).

The cache lives in ``<cache_dir>/<split>/`` and is keyed by :data:`GENERATOR_VERSION`: a cache
written by another generator version is regenerated, never reused.

A *mined* split (test14-hard) is a list of pool scenarios chosen by simulating a planner; this
module only generates the scenarios such a list names (:func:`ensure_entries`). Reading, checking
and re-mining the list is the experiments stage's (``sah_cli/experiments/mining.py``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from sah_cli.scenario.io import load_scenario, read_metadata, save_scenario
from sah_cli.scenario.recipes import ALL_TYPES, GENERATOR_VERSION, TOWN_CHOICES, generate
from sah_cli.scenario.scenario import Scenario
from sah_cli.types import LONG_TAIL_TYPES, NUPLAN_TYPES, SahError, config_int

INDEX_NAME = "index.json"


@dataclass(frozen=True)
class SplitSpec:
    """A benchmark split: ``per_type`` scenarios of each of ``types``, seeds from ``seed_base``."""

    name: str
    types: tuple[str, ...]
    per_type: int
    seed_base: int
    town: str | None = None  # every scenario in this town (the single-city training pools)
    kind: str = "benchmark"  # "benchmark" (simulated and scored) or "training" (a log pool)

    def __post_init__(self) -> None:
        if self.per_type < 1:
            raise SahError(f"split {self.name}: per_type must be >= 1, got {self.per_type}")
        bad = [t for t in self.types if t not in ALL_TYPES]
        if bad:
            raise SahError(f"split {self.name}: unknown scenario type(s) {', '.join(bad)}; "
                           f"valid types: {', '.join(ALL_TYPES)}")

    def entries(self) -> list[tuple[str, str, int]]:
        """(scenario id, type, seed) of every scenario, ordered by type then index."""
        out = []
        for t in self.types:
            for k in range(self.per_type):
                # seeds are disjoint between splits (seed_base differs by 100,000) and between types
                seed = self.seed_base + ALL_TYPES.index(t) * 1000 + k
                out.append((f"{self.name}/{t}/{k:03d}", t, seed))
        return out


#: The built-in benchmark splits (DESIGN.md section 2). test14-hard is mined from the pool by
#: PDM-Closed (not available yet).
SPLITS: dict[str, SplitSpec] = {
    "interplan": SplitSpec("interplan", LONG_TAIL_TYPES, 10, 100_000),
    "val14": SplitSpec("val14", NUPLAN_TYPES, 20, 200_000),
    "test14-random": SplitSpec("test14-random", NUPLAN_TYPES, 20, 300_000),
    "test14-hard-pool": SplitSpec("test14-hard-pool", NUPLAN_TYPES, 100, 400_000),
}


def _pool_types(town: str | None) -> tuple[str, ...]:
    return tuple(t for t in NUPLAN_TYPES if town is None or town in TOWN_CHOICES[t])


#: Training log pools: regular-type logs (2 s + 15 s, i.e. 71 windows of 2 s + 8 s each at a
#: 0.1 s stride). Sizes in the ratio 8 : 33 : 36 as the paper's 7.96 / 32.56 / 35.54 GB:
#: mini 14 x 16 = 224 logs (all four towns, 15,904 windows), singapore 13 x 71 = 923 logs,
#: boston 11 x 92 = 1,012 logs (the types each city has).
POOLS: dict[str, SplitSpec] = {
    "mini": SplitSpec("mini", _pool_types(None), 16, 500_000, kind="training"),
    "singapore": SplitSpec("singapore", _pool_types("singapore"), 71, 600_000, town="singapore",
                           kind="training"),
    "boston": SplitSpec("boston", _pool_types("boston"), 92, 700_000, town="boston", kind="training"),
}
SPLITS.update(POOLS)
#: test14-hard: per type the 20 scenarios of the pool that PDM-Closed scores worst; the mined list
#: ships with the package (sah_cli/data/test14_hard.json, see sah_cli/experiments/mining.py) and its
#: scenarios keep their pool ids.
MINED = {"test14-hard": SplitSpec("test14-hard", NUPLAN_TYPES, 20, 400_000, kind="mined")}
NOT_YET: dict[str, str] = {}


def split_spec(name: str, per_type: int | None = None, types: tuple[str, ...] | None = None) -> SplitSpec:
    """Look up a split by name, optionally overriding its size or types.

    Raises:
        SahError: unknown split (naming the valid ones) or a split that is not available yet.
    """
    if name in NOT_YET:
        raise SahError(f"split '{name}': not implemented yet ({NOT_YET[name]})")
    if name not in SPLITS and name not in MINED:
        raise SahError(f"unknown split '{name}'; valid splits: {', '.join([*SPLITS, *MINED])}")
    spec = SPLITS.get(name) or MINED[name]
    per_type = spec.per_type if per_type is None else config_int(per_type, f"split {name}: per_type")
    return SplitSpec(spec.name, tuple(types) if types else spec.types, per_type, spec.seed_base, spec.town, spec.kind)


def default_cache_dir() -> Path:
    env = os.environ.get("SAH_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "sah"


def cache_file(cache: Path, scenario_id: str) -> Path:
    parts = scenario_id.split("/")
    if len(parts) == 2:  # real-data ids: <split>/<log id>
        return cache / parts[0] / f"{parts[1]}.mcap"
    split, stype, idx = parts
    return cache / split / f"{stype}__{idx}.mcap"


#: Real-data splits: the folder of logs they read (default: the sample shipped with sah).
REAL = {"av2"}


def default_av2_root() -> Path:
    """The Argoverse 2 sample log shipped in the package (with its NOTICE)."""
    import sah_cli.data

    return Path(sah_cli.data.__file__).resolve().parent / "argoverse2"


def real_split_rows(name: str, root: Path | None, cache: Path,
                    speed_limit=None) -> tuple[list[dict], list[tuple[str, str]]]:
    """Load every log folder of a real-data split, store each as a scenario MCAP in the cache.

    Returns (listing rows with the cached file, [(folder, one-line error)] for folders that fail).
    """
    if name != "av2":
        raise SahError(f"unknown real-data split '{name}'")
    from sah_cli.scenario.av2 import load_av2_split

    root = Path(root) if root else default_av2_root()
    if not root.is_dir():
        raise SahError(f"split av2: split.root {root} is not a folder of Argoverse 2 logs")
    scenarios, errors = load_av2_split(root, default_speed_limit=speed_limit)
    rows = []
    for sc in scenarios:
        path = cache_file(cache, sc.id)
        try:
            meta = read_metadata(path) if path.exists() else None
        except SahError:
            meta = None  # a damaged cached copy is rewritten
        if not meta or meta.get("digest") != sc.digest:
            save_scenario(sc, path, generator_version=GENERATOR_VERSION)
        rows.append(listing_row(sc))
    return rows, errors


def _generate_one(args: tuple[str, str, int, str, str | None]) -> dict:
    """Worker: generate one scenario, save it, return its listing row."""
    scenario_id, stype, seed, cache, town = args
    import numpy as np  # noqa: F401  (imported in the worker for its own thread settings)

    sc = generate(stype, scenario_id, seed, town=town)
    path = cache_file(Path(cache), scenario_id)
    save_scenario(sc, path, generator_version=GENERATOR_VERSION)
    return listing_row(sc)


def listing_row(sc: Scenario) -> dict:
    """The columns ``sah scenarios`` prints for a scenario."""
    return {"id": sc.id, "type": sc.type, "town": sc.town, "duration_s": sc.duration_s,
            "num_agents": int(sc.agents.num_agents), "digest": sc.digest}


def _read_index(cache: Path, split: str) -> dict:
    path = cache / split / INDEX_NAME
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}
    if data.get("generator_version") != GENERATOR_VERSION:
        return {}
    return data.get("rows", {})


def _write_index(cache: Path, split: str, rows: dict) -> None:
    path = cache / split / INDEX_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"generator_version": GENERATOR_VERSION, "rows": rows}, indent=0, sort_keys=True))
    os.replace(tmp, path)


def _recover_row(cache: Path, scenario_id: str, seed: int) -> dict | None:
    """The listing row of a cached scenario file that the index does not name yet (the run that
    wrote it was killed before writing the index), when it is of this generator and seed."""
    path = cache_file(cache, scenario_id)
    if not path.exists():
        return None
    try:
        meta = read_metadata(path, check_version=False)
        if (meta.get("generator_version"), meta.get("scenario_id"), meta.get("seed")) != (
                GENERATOR_VERSION, scenario_id, seed):
            return None
        return listing_row(load_scenario(path))
    except SahError:
        return None  # unreadable: generated again


def _valid_cached(cache: Path, scenario_id: str, row: dict | None) -> bool:
    if row is None:
        return False
    path = cache_file(cache, scenario_id)
    if not path.exists():
        return False
    try:
        meta = read_metadata(path, check_version=False)
    except SahError:
        return False
    return meta.get("generator_version") == GENERATOR_VERSION and meta.get("digest") == row.get("digest")


def ensure_split(spec: SplitSpec, cache_dir: Path | None = None, workers: int | None = None,
                 progress: Callable[[int, int], None] | None = None) -> list[dict]:
    """Make sure every scenario of ``spec`` is in the cache; return the listing rows in split order.

    Missing or stale scenarios are generated in a process pool of ``workers`` (default: the
    available cores). ``progress(done, total)`` is called as scenarios finish.
    """
    if spec.kind == "mined":
        raise SahError(f"split {spec.name} is a mined list: its rows come from "
                       "sah_cli.experiments.mining.split_rows, not from the scenario stage")
    return ensure_entries(spec.name, spec.entries(), cache_dir, town=spec.town, workers=workers, progress=progress)


def pool_entries(pool: str, ids: list[str], per_type: int | None = None) -> list[tuple[str, str, int]]:
    """(scenario id, type, seed) of the named scenarios of a built-in split (in the order of ``ids``).

    Raises:
        SahError: an id that is not a scenario of ``pool`` (of its first ``per_type`` per type).
    """
    known = {sid: (sid, t, seed) for sid, t, seed in split_spec(pool, per_type=per_type).entries()}
    bad = [i for i in ids if i not in known]
    if bad:
        raise SahError(f"{len(bad)} scenario id(s) are not in split {pool}, e.g. {bad[0]}")
    return [known[i] for i in ids]


def ensure_entries(split_name: str, entries: list[tuple[str, str, int]], cache_dir: Path | None = None,
                   town: str | None = None, workers: int | None = None,
                   progress: Callable[[int, int], None] | None = None) -> list[dict]:
    """Make sure the scenarios ``entries`` (id, type, seed) of split ``split_name`` are in the cache
    (``<cache>/<split_name>/``); return their listing rows in the order of ``entries``."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    rows = _read_index(cache, split_name)
    recovered = 0
    for sid, _, seed in entries:  # files written before a hard kill (the index is written last)
        if sid not in rows and (row := _recover_row(cache, sid, seed)) is not None:
            rows[sid] = row
            recovered += 1
    todo = [(sid, t, seed) for sid, t, seed in entries if not _valid_cached(cache, sid, rows.get(sid))]
    if recovered and not todo:
        _write_index(cache, split_name, rows)
    done = len(entries) - len(todo)
    if progress:
        progress(done, len(entries))
    if todo:
        workers = workers or min(len(todo), len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                                 else (os.cpu_count() or 1))
        args = [(sid, t, seed, str(cache), town) for sid, t, seed in todo]
        try:
            if workers <= 1:
                results: Iterator[dict] = map(_generate_one, args)
                for row in results:
                    rows[row["id"]] = row
                    done += 1
                    if progress:
                        progress(done, len(entries))
            else:
                pool = ProcessPoolExecutor(max_workers=workers, initializer=_worker_init)
                try:
                    for row in pool.map(_generate_one, args, chunksize=2):
                        rows[row["id"]] = row
                        done += 1
                        if progress:
                            progress(done, len(entries))
                except BaseException:  # Ctrl-C: do not generate the queued scenarios first
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise
                pool.shutdown(wait=True)
        finally:
            # keep what was generated even when interrupted
            _write_index(cache, split_name, rows)
    return [rows[sid] for sid, _, _ in entries]


def _worker_init() -> None:
    # one thread per worker process: the generators are numpy-bound and the pool fills the cores
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def load_split(spec: SplitSpec, cache_dir: Path | None = None, limit: int | None = None,
               per_type_limit: int | None = None, workers: int | None = None,
               progress: Callable[[int, int], None] | None = None) -> Iterator[Scenario]:
    """Yield the scenarios of ``spec`` (generating missing ones first), optionally limited."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    rows = ensure_split(spec, cache, workers=workers, progress=progress)
    for row in select_rows(rows, limit, per_type_limit):
        yield load_scenario(cache_file(cache, row["id"]))


def select_rows(rows: list[dict], limit: int | None, per_type_limit: int | None) -> list[dict]:
    """Rows limited to ``per_type_limit`` per type, then to ``limit`` in total."""
    if limit is not None and limit < 0:
        raise SahError(f"limit must be >= 0, got {limit}")
    if per_type_limit is not None and per_type_limit < 0:
        raise SahError(f"per-type limit must be >= 0, got {per_type_limit}")
    out, seen = [], {}
    for row in rows:
        if per_type_limit is not None:
            seen[row["type"]] = seen.get(row["type"], 0) + 1
            if seen[row["type"]] > per_type_limit:
                continue
        out.append(row)
    return out if limit is None else out[:limit]
