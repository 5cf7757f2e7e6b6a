"""``sah study model-size|dataset-size``: the paper's Tables 4 and 5 (SAH-Drive with differently trained models).

The first argument names the study, the rest are Hydra overrides of ``conf/study.yaml`` (the
simulations) and of ``conf/train.yaml`` (``train.*``, ``dataset.per_type``, ``dataset.val_every``,
``workers``: every training run; ``seed``, ``cache_dir``, ``model.*``: both). Every check of the input
(study name, rows, given checkpoints, a training folder holding other settings, the simulate keys)
happens before the first training or simulation. The work is ``sah_cli.experiments.study``.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from sah_cli.types import SahError

#: Override keys that are the study's variables (or its own paths), with what to write instead.
REFUSED: dict[str, str] = {
    "model": "the models are the study's rows: study.model_size.models=[...] / study.dataset_size.model=...",
    "dataset": "the datasets are the study's rows: study.model_size.dataset=... / study.dataset_size.datasets=[...]",
    "planner": "the study simulates SAH-Drive; change its settings with planner.KEY=VALUE",
    "model.checkpoint": "give a model's checkpoint with study.checkpoints.<model>=PATH",
    "out": "use --out",
    "dry_run": "the study has no dry run",
}


def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def route_overrides(overrides: list[str]) -> tuple[list[str], list[str]]:
    """(overrides of the simulations' ``conf/study.yaml``, overrides of every ``conf/train.yaml``)."""
    sim, train = [], []
    for ov in overrides:
        if "=" not in ov:
            raise SahError(f"'{ov}' is not an override; write key=value (e.g. split.per_type=1)")
        key = _key(ov)
        if key in REFUSED:
            raise SahError(f"sah study: no {key}= override; {REFUSED[key]}")
        if key in ("train", "workers") or key.startswith(("train.", "dataset.")):
            train.append(ov)
        elif key in ("seed", "cache_dir") or key.startswith("model."):
            sim.append(ov)
            train.append(ov)
        else:
            sim.append(ov)
    return sim, train


def _quoted(value) -> str:
    text = str(value)
    return f"'{text}'" if "'" not in text else text


@dataclass(frozen=True)
class StudyPlan:
    """Everything ``run_planned`` needs, checked."""

    name: str
    base: DictConfig
    rows: list  # [StudyRow]
    sim_cfgs: dict[str, DictConfig]
    settings: dict  # row key -> train.Settings
    cache_dir: Path | None
    workers: int | None
    pick: str


def plan_study(name: str, overrides: list[str], out: Path,
               compose: Callable[[str, list[str]], DictConfig]) -> StudyPlan:
    """Compose and check the study: one :class:`StudyRow` per row with its checkpoint source, its
    training settings and its simulate config; SahError (one line) for any bad input."""
    from sah_cli.cli.simulate import controller_name, validate_run_config
    from sah_cli.experiments.study import (
        DATASETS,
        EXPORTED,
        MODELS,
        SHIPPED,
        StudyRow,
        check_names,
        check_study,
        training_state,
    )
    from sah_cli.planners.diffusion.checkpoint import BUILTIN_PREFIX, load_checkpoint
    from sah_cli.planners.diffusion.train import parse_settings
    from sah_cli.planners.registry import check_planner
    from sah_cli.scenario.splits import REAL, split_spec

    check_study(name)
    sim_ovs, train_ovs = route_overrides(overrides)
    sim_ovs = [*sim_ovs, f"study.name={name}"]
    base = compose("study", sim_ovs)
    st = OmegaConf.to_container(base.study, resolve=True)
    pick = str(st.get("checkpoint"))
    if pick not in ("best", "last"):
        raise SahError(f"study.checkpoint must be best or last, got '{pick}'")
    reuse = st.get("reuse_shipped")
    if not isinstance(reuse, bool):
        raise SahError(f"study.reuse_shipped must be true or false, got {reuse!r}")
    split = base.split.name
    if split not in REAL and split_spec(split, per_type=base.split.per_type).kind == "training":
        raise SahError(f"split '{split}' is a training log pool; the study simulates a benchmark split "
                       "(interplan, val14, test14-random, test14-hard, av2)")
    given = {m: p for m, p in (st.get("checkpoints") or {}).items() if p is not None}
    if name == "model-size":
        models = check_names(st["model_size"]["models"], MODELS, "study.model_size.models")
        dataset = check_names(st["model_size"]["dataset"], DATASETS, "study.model_size.dataset")
        if len(dataset) != 1:
            raise SahError("study.model_size.dataset is one dataset, got several")
        pairs = [(m, m, dataset[0]) for m in models]
        extra = sorted(set(given) - set(models))
        if extra:
            raise SahError(f"study.checkpoints.{extra[0]} is set but {extra[0]} is not among study.model_size.models "
                           f"({', '.join(models)})")
    else:
        datasets = check_names(st["dataset_size"]["datasets"], DATASETS, "study.dataset_size.datasets")
        model = check_names(st["dataset_size"]["model"], MODELS, "study.dataset_size.model")
        if len(model) != 1:
            raise SahError("study.dataset_size.model is one model, got several")
        if given:
            raise SahError(f"study.checkpoints.{sorted(given)[0]} applies to model-size; dataset-size trains "
                           "every row with the same settings")
        pairs = [(d, model[0], d) for d in datasets]

    rows, cfgs, settings = [], {}, {}
    for key, model_name, dataset in pairs:
        tcfg = compose("train", [f"model={model_name}", f"dataset={dataset}", *train_ovs])
        s = parse_settings(OmegaConf.to_container(tcfg, resolve=True))
        plain = s.plain()
        train_dir = None
        if model_name in given:
            text = str(given[model_name])
            ckpt = text if text.startswith(BUILTIN_PREFIX) else str(Path(text).expanduser().resolve())
            load_checkpoint(ckpt, expect=OmegaConf.to_container(tcfg.model, resolve=True), model_name=model_name)
            source = "given"
        elif reuse and (model_name, dataset) in SHIPPED and _fits_shipped(
                SHIPPED[(model_name, dataset)], plain, model_name, dataset, compose):
            source, ckpt = "shipped", SHIPPED[(model_name, dataset)]
        else:
            train_dir = out / "train" / key
            training_state(train_dir, plain)  # a folder of another run is an error now, not after hours
            source, ckpt = "trained", str(train_dir / EXPORTED)
        sim_dir = out / "sim" / key
        cfg = compose("study", [*sim_ovs, f"model={model_name}", f"model.checkpoint={_quoted(ckpt)}",
                                f"+out={_quoted(sim_dir)}"])
        validate_run_config(cfg)
        controller_name(cfg)
        if source != "trained":  # a trained row's checkpoint is checked once it exists
            check_planner(OmegaConf.to_container(cfg.planner, resolve=True))
        rows.append(StudyRow(key=key, model=model_name, dataset=dataset, source=source, checkpoint=ckpt,
                             train_dir=train_dir, sim_dir=sim_dir, settings=plain))
        cfgs[key] = cfg
        settings[key] = s
    workers = tcfg.get("workers")
    cache = base.cache_dir
    return StudyPlan(name=name, base=base, rows=rows, sim_cfgs=cfgs, settings=settings,
                     cache_dir=Path(cache) if cache else None, workers=int(workers) if workers else None, pick=pick)


def _fits_shipped(ckpt: str, plain: dict, model_name: str, dataset: str, compose) -> bool:
    """The shipped checkpoint fits a row when the row's training settings are conf/train.yaml's
    defaults for it (what the README says it was trained with) and it was trained on logs of the
    current generator version."""
    from sah_cli.experiments.study import settings_diff
    from sah_cli.planners.diffusion.checkpoint import read_checkpoint, resolve_checkpoint
    from sah_cli.planners.diffusion.train import parse_settings
    from sah_cli.scenario.recipes import GENERATOR_VERSION

    default = parse_settings(OmegaConf.to_container(compose("train", [f"model={model_name}", f"dataset={dataset}"]),
                                                    resolve=True)).plain()
    payload = read_checkpoint(resolve_checkpoint(ckpt, model_name), model_name)
    data = payload.get("dataset", {})
    plain = dict(plain)
    # An explicit train.steps_per_epoch equal to one pass over the shipped run's training windows
    # trains the same weights as the default (null: one pass): the batches are the same permutation.
    windows, batch = data.get("train_windows"), plain.get("batch_size")
    if (default.get("steps_per_epoch") is None and isinstance(windows, int) and isinstance(batch, int) and batch > 0
            and plain.get("steps_per_epoch") == math.ceil(windows / batch)):
        plain["steps_per_epoch"] = None
    if settings_diff(plain, default):
        return False
    return data.get("generator_version") == GENERATOR_VERSION


def run_planned(plan: StudyPlan, out: Path) -> int:
    from rich.console import Console

    from sah_cli.cli.simulate import run_simulate
    from sah_cli.experiments.study import run_study, train_row

    err = Console(stderr=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(plan.base))

    def train(row) -> Path:
        return train_row(row, plan.settings[row.key], plan.cache_dir, plan.workers, err, plan.pick, say=err.print)

    md = run_study(plan.name, plan.rows, plan.sim_cfgs, out, plan.base.split.name, run_simulate, train,
                   say=err.print, simulate_stdout=sys.stderr, pick=plan.pick)
    print(md, end="")
    err.print(f"study table in {out / 'study.md'}, {out / 'study.csv'} and {out / 'study.png'}")
    return 0


def run(args, compose) -> int:
    """``sah study NAME [key=value ...] [--split S] [--out DIR]``."""
    from sah_cli.cli.main import check_out_dir
    from sah_cli.cli.simulate import default_out
    from sah_cli.experiments.study import check_study

    items = list(args.overrides)
    name = items[0] if items and "=" not in items[0] else None
    check_study(name)
    overrides = items[1:]
    if getattr(args, "split", None) is not None:
        overrides.insert(0, f"split={args.split}")
    out = Path(args.out if args.out is not None else default_out("study")).resolve()
    check_out_dir(out)
    plan = plan_study(name, overrides, out, compose)
    return run_planned(plan, out)
