"""The ``sah`` command line: one argparse front end, one Hydra-composed config per subcommand.

Every subcommand takes Hydra ``key=value`` overrides and ``--out DIR``. Configs are composed with
Hydra's compose API from the packaged ``conf/`` folder, so ``sah`` works from any directory.
Errors caused by input print one line and exit 2; there are no tracebacks for bad input.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path

from sah_cli.confdir import conf_dir
from sah_cli.runtime import tune_allocator
from sah_cli.types import SahError

#: Subcommands and the issue that builds each one (for "not implemented yet").
COMMANDS: dict[str, str] = {
    "train": "train the diffusion proposal model",
    "simulate": "closed-loop simulation of a split with a planner",
    "ablate": "all ablation variants of SAH-Drive on a split, as one table",
    "study": "model-size / dataset-size studies (Tables 4 and 5 of the paper)",
    "profile": "per-frame runtime, PDM-Closed vs SAH-Drive",
    "report": "tables (CSV + Markdown) and plots from run folders",
    "scenarios": "list and render the scenarios of a split",
}
#: Drivers that live in their own module ``sah_cli/cli/<name>.py`` as ``run(args, compose) -> int``
#: (``args``: the parsed argparse namespace; ``compose``: :func:`compose`). A module that sets
#: ``PENDING = "<what it waits for>"`` is not built yet and answers "not implemented yet".
MODULE_DRIVERS = ("study", "profile", "report")


def compose(config_name: str, overrides: list[str]):
    """Compose ``conf/<config_name>.yaml`` with ``overrides``; bad overrides become SahError."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import ConfigCompositionException, MissingConfigException, OverrideParseException

    for ov in overrides:
        if "=" not in ov:
            raise SahError(f"'{ov}' is not an override; write key=value (e.g. split.per_type=5)")
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            return hydra_compose(config_name=config_name, overrides=overrides)
    except MissingConfigException as exc:
        found = re.search(r"Could not find '([^'/]+)/", str(exc))
        group = found.group(1) if found else ""
        options = sorted(p.stem for p in (conf_dir() / group).glob("*.yaml")) if group else []
        # the last override of the group is the one Hydra used
        bad = next((ov.split("=", 1)[1] for ov in reversed(overrides) if ov.split("=", 1)[0].lstrip("+") == group),
                   "?")
        if options:
            raise SahError(f"unknown {group} '{bad}'; valid: {', '.join(options)}") from None
        raise SahError(str(exc).splitlines()[0]) from None
    except (ConfigCompositionException, OverrideParseException) as exc:
        first = str(exc).splitlines()[0]
        missing = re.search(r"full_key: (\S+)", str(exc.__cause__ or ""))
        if missing is None:
            raise SahError(first) from None
        raise SahError(_unknown_key_message(config_name, overrides, missing.group(1))) from None


def _unknown_key_message(config_name: str, overrides: list[str], key: str) -> str:
    """``split.types=[a]`` on a config without ``split.types``: name the keys the node has."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import DictConfig
    from omegaconf.errors import OmegaConfBaseException

    parent, _, leaf = key.rpartition(".")
    others = [ov for ov in overrides if ov.split("=", 1)[0].lstrip("+~") != key]
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            node = hydra_compose(config_name=config_name, overrides=others)
        for part in parent.split(".") if parent else []:
            node = node[part]
        keys = sorted(node.keys()) if isinstance(node, DictConfig) else []
    except (HydraException, OmegaConfBaseException, KeyError):  # another override fails too: no key list
        keys = []
    where = f"'{parent}'" if parent else "the config"
    known = f" (its keys: {', '.join(map(str, keys))})" if keys else ""
    return f"{where} has no key '{leaf}'{known}; a new key is added with +{key}=..."


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sah", description="SAH-Drive re-implementation: train, simulate, ablate, study, profile, report.",
        epilog="Every subcommand takes Hydra key=value overrides, e.g. `sah scenarios --split val14 "
               "split.per_type=2`.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, text in COMMANDS.items():
        sp = sub.add_parser(name, help=text, description=text)
        sp.add_argument("overrides", nargs="*", help="Hydra overrides key=value")
        sp.add_argument("--out", type=Path, default=None, help="run folder (default outputs/<command>/<time>)")
        if name in ("scenarios", "simulate", "ablate", "study"):
            sp.add_argument("--split", default=None, help="benchmark split (interplan, val14, test14-random, ...)")
        if name == "train":
            sp.add_argument("--dry-run", action="store_true", help="print parameters and dataset sizes, then exit")
        if name == "scenarios":
            sp.add_argument("--limit", type=int, default=None, help="list at most N scenarios")
            sp.add_argument("--per-type", type=int, default=None, help="list at most N scenarios per type")
            sp.add_argument("--format", choices=("table", "csv"), default=None, help="output format")
            sp.add_argument("--render", type=Path, default=None, help="write one PNG per listed scenario here")
            sp.add_argument("--workers", type=int, default=None, help="generation processes")
            sp.add_argument("--mine", action="store_true",
                            help="test14-hard: mine the list again on every core and rewrite it (= mine=true)")
    return p


def parse_cli(argv: list[str] | None = None) -> argparse.Namespace:
    """The parsed command line. Overrides may come before and after the options
    (``sah study dataset-size --out DIR train.epochs=2``): argparse stops its positional list at the
    first option, so what it leaves over is taken as further overrides, in order; anything else
    left over (an unknown ``--flag``) is argparse's usual error."""
    parser = _parser()
    args, rest = parser.parse_known_args(argv)
    unknown = [r for r in rest if r.startswith("-") or args.command is None]
    if unknown:
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if rest:
        args.overrides = [*args.overrides, *rest]
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_cli(argv)
    tune_allocator()
    if args.command is None:
        _parser().print_help()
        return 0
    runner: dict[str, Callable] = {"scenarios": _run_scenarios, "simulate": _run_simulate, "train": _run_train,
                                   "ablate": _run_ablate}
    try:
        if args.command in MODULE_DRIVERS:
            return _run_module_driver(args)
        return runner[args.command](args)
    except SahError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def _run_module_driver(args) -> int:
    import importlib

    module = importlib.import_module(f"sah_cli.cli.{args.command}")
    pending = getattr(module, "PENDING", None)
    if pending:
        raise SahError(f"sah {args.command}: not implemented yet (comes with {pending})")
    return module.run(args, compose)


def check_out_dir(path, flag: str = "--out") -> None:
    """Reject an output folder that cannot become one, before any work is done: a path that
    exists and is not a folder, a path under a file, or one under a folder this user cannot write
    in. ``None`` (not given) passes."""
    if path is None or str(path) == "":
        return
    p = Path(path)
    if os.path.lexists(p) and not p.is_dir():
        raise SahError(f"{flag} {p} is a file, not a folder" if p.is_file()
                       else f"{flag} {p} exists and is not a folder")
    for parent in (p, *p.parents):  # the nearest existing ancestor (p itself when it exists)
        if os.path.lexists(parent):
            if not parent.is_dir():
                raise SahError(f"{flag} {p}: {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise SahError(f"{flag} {p}: cannot write in {parent}")
            return


def _run_scenarios(args) -> int:
    from sah_cli.cli.scenarios import run_scenarios

    overrides = list(args.overrides)
    if args.split is not None:
        overrides.insert(0, f"split={args.split}")
    for flag, key in (("limit", "split.limit"), ("per_type", "per_type"), ("format", "format"),
                      ("workers", "workers")):
        value = getattr(args, flag)
        if value is not None:
            overrides.append(f"{key}={value}")
    if args.render is not None:
        overrides.append(f"render={args.render.resolve()}")
    if args.mine:
        overrides.append("mine=true")
    cfg = compose("scenarios", overrides)
    check_out_dir(cfg.get("render"), "--render")
    return run_scenarios(cfg)


def _run_simulate(args) -> int:
    from sah_cli.cli.simulate import default_out, run_simulate

    overrides = list(args.overrides)
    if args.split is not None:
        overrides.insert(0, f"split={args.split}")
    out = args.out if args.out is not None else default_out("simulate")
    overrides.append(f"+out={Path(out).resolve()}")
    cfg = compose("simulate", overrides)
    check_out_dir(cfg.get("out"))
    return run_simulate(cfg)


def _run_ablate(args) -> int:
    from sah_cli.cli.ablate import compose_variants, run_ablate
    from sah_cli.cli.simulate import default_out

    overrides = list(args.overrides)
    if args.split is not None:
        overrides.insert(0, f"split={args.split}")
    out = Path(args.out if args.out is not None else default_out("ablate")).resolve()
    base, cfgs = compose_variants(overrides, out, compose)
    check_out_dir(out)
    return run_ablate(base, cfgs, out)


def _run_train(args) -> int:
    from sah_cli.cli.train import run_train

    overrides = list(args.overrides)
    if args.out is not None:
        overrides.append(f"out={args.out.resolve()}")
    if args.dry_run:
        overrides.append("dry_run=true")
    cfg = compose("train", overrides)
    check_out_dir(cfg.get("out"))
    return run_train(cfg)


if __name__ == "__main__":
    sys.exit(main())
