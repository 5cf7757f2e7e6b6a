"""The `sah` command line as a user sees it (run in-process and as a subprocess)."""

from __future__ import annotations

import csv
import io
import os
import subprocess
import sys
from contextlib import redirect_stdout
from pathlib import Path

import pytest

from sah_cli.cli.main import COMMANDS, main


def run_cli(*args, env_cache=None):
    env = dict(os.environ)
    if env_cache is not None:
        env["SAH_CACHE_DIR"] = str(env_cache)
    return subprocess.run([sys.executable, "-m", "sah_cli.cli.main", *args], capture_output=True, text=True,
                          env=env, cwd="/tmp", timeout=300)


def test_help_lists_all_subcommands():
    out = run_cli("--help")
    assert out.returncode == 0
    for name in ("train", "simulate", "ablate", "study", "profile", "report", "scenarios"):
        assert name in out.stdout
    assert set(COMMANDS) == {"train", "simulate", "ablate", "study", "profile", "report", "scenarios"}


def test_every_driver_module_is_built():
    """study / profile / report live in sah_cli/cli/<name>.py; none still says "not implemented yet"."""
    import importlib

    from sah_cli.cli.main import MODULE_DRIVERS

    for name in MODULE_DRIVERS:
        module = importlib.import_module(f"sah_cli.cli.{name}")
        assert not getattr(module, "PENDING", None) and callable(module.run), name


def test_overrides_may_follow_the_options(capsys):
    from sah_cli.cli.main import parse_cli

    args = parse_cli(["study", "dataset-size", "--out", "X", "train.steps_per_epoch=225", "--split", "val14", "seed=1"])
    assert args.overrides == ["dataset-size", "train.steps_per_epoch=225", "seed=1"]
    assert str(args.out) == "X" and args.split == "val14"
    assert parse_cli(["simulate", "seed=2"]).overrides == ["seed=2"]
    with pytest.raises(SystemExit) as exc:  # an unknown flag is still argparse's usage error
        parse_cli(["simulate", "seed=2", "--bogus"])
    assert exc.value.code == 2 and "unrecognized arguments: --bogus" in capsys.readouterr().err
    # an override after an option reaches the command: here its one-line error
    assert main(["scenarios", "--split", "val14", "seeed=3"]) == 2
    assert "seeed" in capsys.readouterr().err


def test_bad_inputs_are_one_line_errors(capsys):
    assert main(["scenarios", "--split", "val15"]) == 2
    err = capsys.readouterr().err
    assert "unknown split 'val15'" in err and "interplan" in err and "val14" in err
    assert main(["scenarios", "seeed=3"]) == 2
    assert "seeed" in capsys.readouterr().err
    assert main(["scenarios", "--limit", "-2"]) == 2
    assert "limit must be >= 0" in capsys.readouterr().err
    assert main(["scenarios", "split.per_type=0"]) == 2
    assert "per_type" in capsys.readouterr().err
    assert main(["scenarios", "notanoverride"]) == 2
    assert "key=value" in capsys.readouterr().err
    assert main(["scenarios", "split.per_type=abc"]) == 2
    assert "per_type must be an integer, got abc" in capsys.readouterr().err
    assert main(["scenarios", "split.types=[nudge]"]) == 2  # a key the config lacks: name the ones it has
    assert "'split' has no key 'types' (its keys: limit, name, per_type); a new key is added with +split.types=" \
        in capsys.readouterr().err


@pytest.mark.parametrize("override,message", [
    ("max_steps=abc", "max_steps must be an integer, got abc"),
    ("seed=2.5", "seed must be an integer, got 2.5"),
    ("worker.workers=0", "worker.workers must be >= 1, got 0"),
    ("planner.use_speed_limit=maybe", "planner.use_speed_limit: must be true or false"),
])
def test_bad_run_values_stop_the_run_before_any_scenario(override, message, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--split", "interplan", "split.per_type=1", "split.limit=1", "planner=idm", override,
                 "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not (out / "results.csv").exists()


@pytest.mark.parametrize("args", [
    ["scenarios", "--split", "interplan", "--render", "{file}"],
    ["scenarios", "--split", "interplan", "--render", "{file}/png"],
    ["simulate", "--split", "val14", "split.per_type=1", "split.limit=1", "--out", "{file}"],
    ["simulate", "--split", "val14", "split.per_type=1", "split.limit=1", "--out", "{file}/sub/run"],
    ["train", "--out", "{file}"],
], ids=["render-file", "render-under-file", "out-file", "out-under-file", "train-out-file"])
def test_out_folder_that_is_a_file_is_a_one_line_error(args, tmp_path, monkeypatch, capsys):
    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv("SAH_CACHE_DIR", str(cache))
    file = tmp_path / "taken"
    file.write_text("not a folder")
    assert main([a.format(file=file) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --") and err.count("\n") == 1 and f"{file} is a file, not a folder" in err
    # rejected before any work: nothing generated, the file untouched
    assert list(cache.iterdir()) == [] and file.read_text() == "not a folder"


def test_scenarios_csv_and_render(small_val14, cache_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("SAH_CACHE_DIR", str(cache_dir))
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["scenarios", "--split", "val14", "split.per_type=1", "--format", "csv", "--render",
                   str(tmp_path / "png"), "--limit", "3"])
    assert rc == 0
    rows = list(csv.DictReader(io.StringIO(buf.getvalue())))
    assert list(rows[0]) == ["id", "type", "town", "duration_s", "num_agents", "digest"]
    assert len(rows) == 3 and rows[0]["digest"] == small_val14[0].digest
    pngs = sorted(Path(tmp_path / "png").glob("*.png"))
    assert len(pngs) == 3 and all(p.stat().st_size > 10_000 for p in pngs)


def test_scenarios_from_another_folder(small_interplan, cache_dir):
    out = run_cli("scenarios", "--split", "interplan", "split.per_type=1", "--format", "csv", env_cache=cache_dir)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 9 and lines[0].startswith("id,type,town")
