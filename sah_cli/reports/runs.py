"""Run folders in, comparable result sets out: the input side of ``sah report``.

``discover`` turns the RUN_DIR arguments into run folders (a folder with ``results.csv``; an
``sah ablate`` / ``sah study`` folder is expanded into the run folders inside it). ``load_run`` reads
one folder's ``results.csv`` and ``config.yaml`` into :class:`RunPart` s, one per (split,
observation, planner). ``collect`` groups the parts into table rows and cells:

- a *row* is one planner configuration: planner name and config, the model config of planners that
  use the diffusion model, the controller and ``max_steps``;
- a *cell* of a row is one (split, observation); the parts of a cell that also agree on the
  scenario set, the generator version and the observation config are runs of the same
  configuration with different ``seed`` values, and are pooled.

Nothing disagreeing is mixed: a planner name with two configurations, or a cell with two scenario
sets, becomes two rows with their own labels; cells of one split on other scenarios than the
others, and cells of another generator version, are marked and described in ``notes``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from sah_cli.types import SahError

#: Columns a results.csv must have for the report.
REQUIRED = ("scenario_id", "scenario_type", "split", "planner", "observation", "score", "status")
#: Planners whose results depend on the diffusion model config (``model``).
MODEL_PLANNERS = frozenset({"sah_drive", "sah_rule_only", "sah_learning_only", "sah_score_rule",
                            "sah_scenario_rule", "sah_neuron_only", "diffusion_es", "diffusion_es_fast"})
#: Row order of the tables (the paper's baselines, then SAH-Drive and its ablations as in Table 3).
PLANNER_ORDER = ("log_replay", "idm", "pdm_closed", "diffusion_es", "sah_drive", "sah_learning_only",
                 "sah_rule_only", "sah_score_rule", "sah_scenario_rule", "sah_neuron_only")
#: How deep ``discover`` looks for run folders inside a folder that is not one.
MAX_DEPTH = 3
#: Marks of cells that are not comparable with the rest (explained in the notes).
MARK_SCENARIOS = "†"
MARK_GENERATOR = "‡"


@dataclass(frozen=True)
class RunPart:
    """The result rows of one run folder for one (split, observation, planner).

    ``scenario_ids`` is sorted; ``scenario_types`` and ``scores`` ``[n]`` follow it. A failed
    scenario scores 0 (it did not drive), as in the run's own summary.
    """

    path: Path
    split: str
    observation: str
    planner: str
    seed: int | None
    generator_version: str | None
    row_config: dict  # planner, model (where used), controller, max_steps
    observation_config: dict
    scenario_ids: tuple[str, ...]
    scenario_types: tuple[str, ...]
    scores: np.ndarray
    failed: int

    @property
    def scenario_digest(self) -> str:
        return hashlib.sha1("\n".join(self.scenario_ids).encode()).hexdigest()[:12]


@dataclass(frozen=True)
class Cell:
    """One (row, split, observation): the pooled parts (one per seed, in seed order)."""

    row: int
    split: str
    observation: str
    parts: tuple[RunPart, ...]
    mark: str = ""

    @property
    def scenario_ids(self) -> tuple[str, ...]:
        return self.parts[0].scenario_ids

    @property
    def scenario_types(self) -> tuple[str, ...]:
        return self.parts[0].scenario_types

    @property
    def seeds(self) -> tuple[int | None, ...]:
        return tuple(p.seed for p in self.parts)

    def scores(self) -> np.ndarray:
        """``[n scenarios, k seeds]``."""
        return np.stack([p.scores for p in self.parts], axis=1)


@dataclass(frozen=True)
class Row:
    label: str
    planner: str


@dataclass(frozen=True)
class Collection:
    rows: tuple[Row, ...]
    cells: tuple[Cell, ...]
    notes: tuple[str, ...] = field(default_factory=tuple)

    def cell(self, row: int, split: str, observation: str) -> Cell | None:
        for c in self.cells:
            if c.row == row and c.split == split and c.observation == observation:
                return c
        return None


# ---------------------------------------------------------------------------------------------
# discovery


def _is_run(p: Path) -> bool:
    return (p / "results.csv").is_file()


def _unfinished_run(p: Path) -> bool:
    """A folder ``sah simulate`` started (it writes config.yaml and simulate.log first) without results."""
    return (p / "config.yaml").is_file() and ((p / "simulate.log").is_file() or (p / "rows").is_dir())


def _runs_inside(folder: Path, depth: int, unfinished: list[Path]) -> list[Path]:
    found: list[Path] = []
    for sub in sorted(q for q in folder.iterdir() if q.is_dir()):
        if _is_run(sub):
            found.append(sub)
        elif _unfinished_run(sub):
            unfinished.append(sub)
        elif depth > 1:
            found += _runs_inside(sub, depth - 1, unfinished)
    return found


def discover(paths: Sequence[Path]) -> tuple[list[Path], list[str]]:
    """The run folders named by ``paths`` (each a run folder, or a folder of run folders such as an
    ``sah ablate`` output), without repeats, and notes on what was left out; SahError (one line) for
    no paths, a missing path, a file, an empty folder, or a folder with no results.csv anywhere."""
    if not paths:
        raise SahError("no run folders given; usage: sah report RUN_DIR... [key=value ...]")
    runs: list[Path] = []
    notes: list[str] = []
    for raw in paths:
        p = Path(raw)
        if not p.exists():
            raise SahError(f"{p}: no such folder")
        if not p.is_dir():
            raise SahError(f"{p} is a file, not a run folder")
        if not any(p.iterdir()):
            raise SahError(f"{p}: empty folder (no results.csv)")
        if _is_run(p):
            found = [p]
        else:
            unfinished: list[Path] = []
            found = _runs_inside(p, MAX_DEPTH, unfinished)
            if not found:
                more = f" ({len(unfinished)} run(s) inside without results: not finished?)" if unfinished else ""
                raise SahError(f"{p}: no results.csv (not a run folder, and no run folders inside){more}")
            notes += [f"{u}: a run without results.csv (not finished?): left out" for u in unfinished]
        for f in found:
            if any(f.resolve() == r.resolve() for r in runs):
                notes.append(f"{f}: given twice: read once")
            else:
                runs.append(f)
    return runs, notes


# ---------------------------------------------------------------------------------------------
# one run folder


def _load_config(path: Path) -> dict:
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    f = path / "config.yaml"
    if not f.is_file():
        raise SahError(f"{path}: no config.yaml (not a sah run folder?): its configuration cannot be checked")
    try:
        cfg = OmegaConf.load(f)
        try:
            data = OmegaConf.to_container(cfg, resolve=True)
        except OmegaConfBaseException:
            data = OmegaConf.to_container(cfg, resolve=False)
    except (OmegaConfBaseException, ValueError, OSError) as exc:
        raise SahError(f"{f}: not readable: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise SahError(f"{f}: not a mapping")
    return data


def _int_or_none(v) -> int | None:
    return int(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and float(v).is_integer() else None


def _text(v) -> str | None:
    return None if v is None or (isinstance(v, float) and np.isnan(v)) else str(v)


def load_run(path: Path) -> list[RunPart]:
    """The parts of one run folder (one per split / observation / planner of its rows)."""
    f = path / "results.csv"
    try:
        df = pd.read_csv(f, keep_default_na=False, na_values=[""])
    except pd.errors.EmptyDataError:
        raise SahError(f"{f}: empty file (no result rows)") from None
    except (pd.errors.ParserError, UnicodeDecodeError, OSError) as exc:
        raise SahError(f"{f}: not readable as CSV: {str(exc).splitlines()[0]}") from None
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise SahError(f"{f}: missing column(s) {', '.join(missing)} (not a sah results file?)")
    if df.empty:
        raise SahError(f"{f}: no result rows")
    cfg = _load_config(path)
    score = pd.to_numeric(df["score"], errors="coerce")
    ok = df["status"].astype(str) == "ok"
    if (ok & score.isna()).any():
        bad = df.loc[ok & score.isna(), "scenario_id"].iloc[0]
        raise SahError(f"{f}: scenario {bad} is ok but its score is not a number")
    df = df.assign(_score=score.where(ok, 0.0).astype(float), _failed=(~ok).astype(int))
    for c in ("split", "planner", "observation", "scenario_id", "scenario_type"):
        df[c] = df[c].astype(str)
    seed = _int_or_none(cfg.get("seed"))
    # a sampling planner carries the run's seed in its own config (planner.seed: ${seed}); it is the
    # seed of that planner's samples, so it names the part's seed and stays out of the configuration
    # compared for pooling (seeds of one configuration are pooled, not told apart)
    planner_cfg = dict(cfg.get("planner") or {})
    if "seed" in planner_cfg:
        planner_seed = _int_or_none(planner_cfg.pop("seed"))
        seed = planner_seed if planner_seed is not None else seed
    parts = []
    for (split, obs, planner), g in df.groupby(["split", "observation", "planner"], sort=True):
        if g["scenario_id"].duplicated().any():
            dup = g.loc[g["scenario_id"].duplicated(), "scenario_id"].iloc[0]
            raise SahError(f"{f}: scenario {dup} appears twice")
        versions = {_text(v) for v in g["generator_version"]} if "generator_version" in g.columns else set()
        if len(versions) > 1:
            raise SahError(f"{f}: rows of {len(versions)} generator versions ({', '.join(map(str, versions))})")
        version = versions.pop() if versions else _text(cfg.get("generator_version"))
        part_seed = seed
        if "seed" in g.columns:  # a seed column, where results carry one, wins over the config's
            seeds = set(pd.to_numeric(g["seed"], errors="coerce").dropna().astype(int))
            if len(seeds) > 1:
                raise SahError(f"{f}: rows of several seeds ({', '.join(map(str, sorted(seeds)))}) in one run")
            part_seed = seeds.pop() if seeds else seed
        controllers = sorted(set(g["controller"].astype(str))) if "controller" in g.columns else []
        controller = ",".join(controllers) if controllers else str((cfg.get("controller") or {}).get("name"))
        row_config = {"planner": planner_cfg, "controller": controller, "max_steps": cfg.get("max_steps")}
        if planner in MODEL_PLANNERS or planner_cfg.get("inner") in MODEL_PLANNERS:
            row_config["model"] = cfg.get("model")
        g = g.sort_values("scenario_id")
        parts.append(RunPart(path=path, split=split, observation=obs, planner=planner, seed=part_seed,
                             generator_version=version, row_config=row_config,
                             observation_config=cfg.get("observation") or {},
                             scenario_ids=tuple(g["scenario_id"]), scenario_types=tuple(g["scenario_type"]),
                             scores=g["_score"].to_numpy(dtype=float), failed=int(g["_failed"].sum())))
    return parts


# ---------------------------------------------------------------------------------------------
# grouping


def _canon(d) -> str:
    return json.dumps(d, sort_keys=True, default=str)


def _flat(d, prefix: str = "") -> dict[str, object]:
    if isinstance(d, dict):
        out: dict[str, object] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def config_differences(a: dict, b: dict, limit: int = 4) -> str:
    """The keys where two configs differ, e.g. ``planner.headway_time 1.5 vs 2.0``."""
    fa, fb = _flat(a), _flat(b)
    diffs = [f"{k} {fa.get(k, '(unset)')} vs {fb.get(k, '(unset)')}" for k in sorted(set(fa) | set(fb))
             if fa.get(k, "(unset)") != fb.get(k, "(unset)")]
    more = f" and {len(diffs) - limit} more" if len(diffs) > limit else ""
    return "; ".join(diffs[:limit]) + more


def _batch_key(p: RunPart) -> tuple:
    return (p.generator_version, _canon(p.observation_config), p.scenario_digest)


def _batch_difference(a: RunPart, b: RunPart) -> str:
    why = []
    if a.scenario_digest != b.scenario_digest:
        why.append(f"scenario sets ({len(a.scenario_ids)} vs {len(b.scenario_ids)} scenarios"
                   f"{', same count, other ids' if len(a.scenario_ids) == len(b.scenario_ids) else ''})")
    if a.generator_version != b.generator_version:
        why.append(f"generator version {a.generator_version or 'unknown'} vs {b.generator_version or 'unknown'}")
    if _canon(a.observation_config) != _canon(b.observation_config):
        why.append(f"observation config: {config_differences(a.observation_config, b.observation_config)}")
    return ", ".join(why)


def _runs_text(parts: Iterable[RunPart]) -> str:
    return ", ".join(f"{p.path} (seed {p.seed})" for p in parts)


def _pool(parts: list[RunPart], notes: list[str]) -> tuple[RunPart, ...]:
    """One part per seed (in seed order); a repeated seed is noted and left out."""
    by_seed: dict = {}
    for p in parts:
        if p.seed in by_seed:
            first = by_seed[p.seed]
            same = np.array_equal(first.scores, p.scores)
            notes.append(f"{p.path} repeats {first.path} ({p.planner}, {p.split}/{p.observation}, seed {p.seed}, "
                         f"same configuration) with {'identical' if same else 'different'} scores: left out")
        else:
            by_seed[p.seed] = p
    return tuple(by_seed[s] for s in sorted(by_seed, key=lambda s: (s is None, s if s is not None else 0)))


def _order(planner: str) -> int:
    return PLANNER_ORDER.index(planner) if planner in PLANNER_ORDER else len(PLANNER_ORDER)


def collect(parts: Sequence[RunPart], extra_notes: Sequence[str] = ()) -> Collection:
    """Group run parts into labelled rows and pooled cells, with the mismatch marks and notes."""
    notes: list[str] = list(extra_notes)
    # row configurations, in first-seen order per planner
    configs: list[tuple[str, str]] = []  # (planner, canonical row config)
    cfg_of: dict[tuple[str, str], dict] = {}
    for p in parts:
        key = (p.planner, _canon(p.row_config))
        if key not in cfg_of:
            configs.append(key)
            cfg_of[key] = p.row_config
    configs.sort(key=lambda k: (_order(k[0]), k[0]))  # stable: first-seen order within a planner

    rows: list[tuple[str, list[RunPart]]] = []  # (planner, the parts of each cell's batch k) per row
    cells: list[tuple[int, str, str, list[RunPart]]] = []
    described: list[tuple[int, int, str]] = []  # (row, the row it differs from, how)
    for planner, canon in configs:
        mine = [p for p in parts if (p.planner, _canon(p.row_config)) == (planner, canon)]
        by_cell: dict[tuple[str, str], dict[tuple, list[RunPart]]] = {}
        for p in mine:
            by_cell.setdefault((p.split, p.observation), {}).setdefault(_batch_key(p), []).append(p)
        depth = max(len(b) for b in by_cell.values())
        base = len(rows)
        rows += [(planner, []) for _ in range(depth)]
        first = next(c for c in configs if c[0] == planner)
        if first != (planner, canon):
            ref = next(i for i, (pl, _) in enumerate(rows) if pl == planner)
            described.append((base, ref, "its configuration differs: "
                              f"{config_differences(cfg_of[first], cfg_of[(planner, canon)])}"))
        for (split, obs), batches in by_cell.items():
            ordered = sorted(batches.values(), key=lambda ps: (-len(ps[0].scenario_ids), str(ps[0].path)))
            for k, ps in enumerate(ordered):
                cells.append((base + k, split, obs, ps))
                rows[base + k][1].extend(ps)
                if k:
                    described.append((base + k, base, f"its {split}/{obs} results differ in "
                                      f"{_batch_difference(ordered[0][0], ps[0])}"))

    # labels: the planner name, numbered where one name has several rows
    count: dict[str, int] = {}
    for planner, _ in rows:
        count[planner] = count.get(planner, 0) + 1
    seen: dict[str, int] = {}
    labels = []
    for planner, _ in rows:
        seen[planner] = seen.get(planner, 0) + 1
        labels.append(planner if count[planner] == 1 else f"{planner} ({seen[planner]})")
    for i, ref, why in described:
        notes.append(f"{labels[i]} is a row of its own, not pooled with {labels[ref]}: {why} "
                     f"[runs: {_runs_text(rows[i][1])}]")

    pooled = [(r, s, o, _pool(ps, notes)) for r, s, o, ps in cells]
    for r, s, o, ps in pooled:
        for p in ps:
            if p.failed:
                notes.append(f"{labels[r]} {s}/{o}: {p.failed} of {len(p.scenario_ids)} scenarios failed (scored 0) "
                             f"[{p.path}]")
    marks = _mismatch_marks(pooled, labels, notes)
    out_cells = tuple(Cell(row=r, split=s, observation=o, parts=ps, mark=marks.get((r, s, o), ""))
                      for r, s, o, ps in sorted(pooled, key=lambda c: (c[0], c[1], c[2])))
    return Collection(rows=tuple(Row(labels[i], rows[i][0]) for i in range(len(rows))), cells=out_cells,
                      notes=tuple(notes))


def _reference(values: list, size: list[int]):
    """The most common value (ties: the one with more scenarios, then the first)."""
    best = None
    for i, v in enumerate(values):
        key = (values.count(v), size[i], -i)
        if best is None or key > best[0]:
            best = (key, v)
    return best[1]


def _mismatch_marks(cells: list[tuple[int, str, str, tuple[RunPart, ...]]], labels: list[str],
                    notes: list[str]) -> dict[tuple[int, str, str], str]:
    marks: dict[tuple[int, str, str], str] = {}
    # scenario sets, per split
    for split in sorted({c[1] for c in cells}):
        group = [c for c in cells if c[1] == split]
        digests = [c[3][0].scenario_digest for c in group]
        if len(set(digests)) < 2:
            continue
        sizes = [len(c[3][0].scenario_ids) for c in group]
        ref = _reference(digests, sizes)
        ref_cell = group[digests.index(ref)]
        odd = [c for c, d in zip(group, digests) if d != ref]
        for r, s, o, _ in odd:
            marks[(r, s, o)] = marks.get((r, s, o), "") + MARK_SCENARIOS
        notes.append(
            f"{MARK_SCENARIOS} split {split}: {len(odd)} of {len(group)} result sets were run on other scenarios than "
            f"the {len(ref_cell[3][0].scenario_ids)} of {labels[ref_cell[0]]} ({ref_cell[2]}, {ref_cell[3][0].path}); "
            "their scores are not comparable: "
            + "; ".join(f"{labels[r]} ({o}): {len(ps[0].scenario_ids)} scenarios"
                        f"{f', {len(set(ps[0].scenario_ids) & set(ref_cell[3][0].scenario_ids))} shared'}"
                        f" [{ps[0].path}]" for r, _, o, ps in odd))
    # generator version, over the whole report (real-data splits have no generator)
    from sah_cli.scenario.splits import REAL

    generated = [c for c in cells if c[1] not in REAL]
    versions = [c[3][0].generator_version for c in generated]
    known = {v for v in versions if v is not None}
    if len(set(versions)) > 1:
        ref = _reference(versions, [len(c[3][0].scenario_ids) for c in generated])
        odd = [c for c, v in zip(generated, versions) if v != ref]
        for r, s, o, _ in odd:
            marks[(r, s, o)] = marks.get((r, s, o), "") + MARK_GENERATOR
        notes.append(f"{MARK_GENERATOR} scenario generator version: most result sets have {ref or 'none recorded'}; "
                     "these differ and are not comparable: "
                     + "; ".join(f"{labels[r]} {s}/{o}: {ps[0].generator_version or 'none recorded'} [{ps[0].path}]"
                                 for r, s, o, ps in odd))
    elif generated and not known:
        notes.append("the run folders record no scenario generator version (results column or config key "
                     "`generator_version`): whether their scenarios come from the same generator could not be checked")
    return marks
