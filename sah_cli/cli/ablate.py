"""``sah ablate``: SAH-Drive and its ablation variants on one split -> the paper's Table 3.

Each variant is one ``sah simulate`` run (``run_simulate``) into ``<out>/<variant>/``; the table
is built by ``sah_cli.experiments.ablate``. Every check of the input happens before the first
simulation.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from sah_cli.types import SahError


def compose_variants(overrides: list[str], out: Path,
                     compose: Callable[[str, list[str]], DictConfig]) -> tuple[DictConfig, dict[str, DictConfig]]:
    """The composed ``conf/ablate.yaml`` and, per variant, the simulate config of its run
    (``planner=<variant>``, ``out=<out>/<variant>``); SahError for any bad input."""
    from sah_cli.cli.simulate import controller_name, validate_run_config
    from sah_cli.experiments.ablate import check_variants
    from sah_cli.planners.registry import check_planner
    from sah_cli.scenario.splits import REAL, split_spec

    for ov in overrides:
        if ov.split("=", 1)[0].lstrip("+~") == "planner":
            raise SahError("sah ablate runs SAH-Drive's variants; pick them with ablate.variants=[...], not planner=")
    base = compose("ablate", overrides)
    from sah_cli.reports.stats import check_bootstrap

    abl = OmegaConf.to_container(base.ablate, resolve=True)
    variants = check_variants(abl.get("variants"))
    check_bootstrap(abl.get("bootstrap"), "ablate.bootstrap")
    name = base.split.name
    if name not in REAL and split_spec(name, per_type=base.split.per_type).kind == "training":
        raise SahError(f"split '{name}' is a training log pool; ablate on a benchmark split "
                       "(interplan, val14, test14-random, test14-hard, av2)")
    cfgs = {}
    for v in variants:
        cfg = compose("ablate", [*overrides, f"planner={v}", f"+out={out / v}"])
        validate_run_config(cfg)
        check_planner(OmegaConf.to_container(cfg.planner, resolve=True))
        controller_name(cfg)
        cfgs[v] = cfg
    return base, cfgs


def run_ablate(base: DictConfig, cfgs: dict[str, DictConfig], out: Path) -> int:
    from rich.console import Console

    from sah_cli.cli.simulate import run_simulate
    from sah_cli.experiments.ablate import run_ablation

    err = Console(stderr=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(base))
    boot = base.ablate.bootstrap  # checked by compose_variants
    md = run_ablation(cfgs, out, base.split.name, run_simulate, say=err.print, simulate_stdout=sys.stderr,
                      resamples=int(boot.resamples), confidence=float(boot.confidence), seed=int(base.seed))
    print(md, end="")
    err.print(f"ablation table in {out / 'ablation.md'} and {out / 'ablation.csv'}")
    return 0
