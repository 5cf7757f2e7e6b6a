"""`sah study model-size|dataset-size`: the Table 4 / 5 builder on fixed rows, bad input, the shipped-checkpoint
rule, and tiny end-to-end runs of both studies (interrupted and resumed).

Training runs on hand-made ego logs (``load_dataset`` is replaced, so no log pool is generated) with the real
d8 / d16 / d32 models for a few steps; the simulations are real SAH-Drive runs of a few interplan scenarios.
"""

from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from sah_cli.cli.main import compose, main
from sah_cli.cli.study import plan_study, route_overrides
from sah_cli.experiments.study import (
    INFO_COLUMNS,
    check_names,
    check_study,
    settings_diff,
    study_markdown,
    study_table,
    training_state,
)
from sah_cli.planners.diffusion import dataset as ds
from sah_cli.planners.diffusion import train as tr
from sah_cli.types import EGO_STATE_DIM, SahError, StateIdx

# --- the table from fixed rows ---------------------------------------------------------------------


def _summary(scores: dict[str, float], failed: int = 0) -> pd.DataFrame:
    rows = [{"scenario_type": t, "scenarios": 2, "failed": 0, "score": s} for t, s in scores.items()]
    rows.append({"scenario_type": "overall", "scenarios": 2 * len(scores), "failed": failed,
                 "score": float(np.mean(list(scores.values())))})
    return pd.DataFrame(rows)


def _results(wall: list[float]) -> pd.DataFrame:
    return pd.DataFrame({"status": ["ok"] * len(wall), "wall_s": wall})


MODEL_RECORDS = [
    {"key": "d8", "model": "d8", "feature_dim": 8, "parameters": 143043, "checkpoint_mb": 0.61, "source": "trained",
     "dataset": "mini", "train_windows": 14342, "steps": 3150, "best_step": 2925, "min_ade": 1.9,
     "train_wall_s": 400.0},
    {"key": "d16", "model": "d16", "feature_dim": 16, "parameters": 283523, "checkpoint_mb": 1.174621,
     "source": "shipped", "dataset": "mini", "train_windows": 14342, "steps": 3150, "best_step": 2700,
     "min_ade": 1.78},
    {"key": "d32", "model": "d32", "feature_dim": 32, "parameters": 581379, "checkpoint_mb": 2.37, "source": "given",
     "dataset": "mini", "train_windows": 14342, "steps": math.nan, "best_step": 3150, "min_ade": 1.7},
]


def test_model_size_table_layout_from_fixed_rows():
    # the paper's Table 4 figures for two interplan types (overall = their mean)
    summaries = {"d8": _summary({"construction_zone": 60.0, "accident_zone": 40.0}),
                 "d16": _summary({"construction_zone": 70.0, "accident_zone": 45.0}, failed=1),
                 "d32": _summary({"accident_zone": 50.0})}  # a row without one type
    results = {"d8": _results([2.0, 4.0]), "d16": _results([3.0]), "d32": _results([])}
    t = study_table("model-size", MODEL_RECORDS, summaries, results, "interplan")
    assert list(t.columns) == [*INFO_COLUMNS["model-size"], "interPlan", "construction_zone", "accident_zone"]
    assert list(t["model"]) == ["d8", "d16", "d32"] and list(t["parameters"]) == [143043, 283523, 581379]
    assert list(t["interPlan"]) == [50.0, 57.5, 50.0] and np.isnan(t.loc[2, "construction_zone"])
    assert list(t["failed"]) == [0, 1, 0] and list(t["scenarios"]) == [4, 4, 2]
    assert t.loc[0, "sim_s_per_scenario"] == 3.0 and np.isnan(t.loc[2, "sim_s_per_scenario"])
    assert np.isnan(t.loc[1, "train_wall_s"]) and np.isnan(t.loc[2, "steps"])
    assert study_markdown("model-size", t).splitlines() == [
        "| Model | Feature dim | Parameters | Checkpoint (MB) | interPlan | construction_zone | accident_zone |",
        "|---|---:|---:|---:|---:|---:|---:|",
        "| d8 | 8 | 143,043 | 0.61 | 50.0 | 60.0 | 40.0 |",
        "| d16 | 16 | 283,523 | 1.17 | 57.5 | 70.0 | 45.0 |",
        "| d32 | 32 | 581,379 | 2.37 | 50.0 | - | 50.0 |",
    ]


def test_dataset_size_table_layout_from_fixed_rows():
    records = [
        {"key": "mini", "dataset": "mini", "model": "d16", "log_pools": "mini 224", "logs": 224,
         "train_windows": 14342, "val_windows": 1562, "windows": 15904, "source": "shipped"},
        {"key": "mini_singapore", "dataset": "mini_singapore", "model": "d16",
         "log_pools": "mini 224 + singapore 923", "logs": 1147, "train_windows": 70000, "val_windows": 8000,
         "windows": 78000, "source": "trained"},
    ]
    summaries = {"mini": _summary({"nudge": 80.0}), "mini_singapore": _summary({"nudge": 85.5})}
    results = {k: _results([1.0]) for k in summaries}
    t = study_table("dataset-size", records, summaries, results, "val14")
    assert list(t.columns) == [*INFO_COLUMNS["dataset-size"], "val14", "nudge"]
    assert study_markdown("dataset-size", t).splitlines() == [
        "| Dataset | Windows | Log pools | val14 | nudge |",
        "|---|---:|---:|---:|---:|",
        "| mini | 15,904 | mini 224 | 80.0 | 80.0 |",
        "| mini_singapore | 78,000 | mini 224 + singapore 923 | 85.5 | 85.5 |",
    ]
    with pytest.raises(SahError, match="unknown study 'size'"):
        study_table("size", records, summaries, results, "val14")


# --- names, overrides, settings ---------------------------------------------------------------------

def test_names_and_override_routing():
    assert check_study("model-size") == "model-size"
    with pytest.raises(SahError, match="unknown study 'model'; valid: model-size, dataset-size"):
        check_study("model")
    with pytest.raises(SahError, match="needs a study name"):
        check_study(None)
    assert check_names(["d32", "d8", "d32"], ("d8", "d16", "d32"), "k") == ["d32", "d8"]
    assert check_names("d16", ("d8", "d16", "d32"), "k") == ["d16"]
    with pytest.raises(SahError, match="k is empty"):
        check_names([], ("d8",), "k")
    sim, train = route_overrides(["train.epochs=1", "dataset.per_type=2", "workers=1", "seed=3", "model.eta=0.5",
                                  "split.per_type=1", "planner.regulator.n_init=32", "max_steps=5"])
    assert train == ["train.epochs=1", "dataset.per_type=2", "workers=1", "seed=3", "model.eta=0.5"]
    assert sim == ["seed=3", "model.eta=0.5", "split.per_type=1", "planner.regulator.n_init=32", "max_steps=5"]
    for bad in ("model=d8", "dataset=mini", "planner=idm", "model.checkpoint=x.pt", "+out=/tmp/x"):
        with pytest.raises(SahError, match="no .*= override"):
            route_overrides([bad])


def test_settings_diff_ignores_threads_and_resume():
    a = tr.parse_settings(OmegaConf.to_container(compose("train", ["train.threads=1"])))
    b = tr.parse_settings(OmegaConf.to_container(compose("train", ["train.resume=false"])))
    assert settings_diff(a.plain(), b.plain()) == []
    c = tr.parse_settings(OmegaConf.to_container(compose("train", ["train.lr=0.002"])))
    assert settings_diff(a.plain(), c.plain()) == ["lr 0.001 vs 0.002"]


def test_training_state_of_a_run_folder(tmp_path):
    s = tr.parse_settings(OmegaConf.to_container(compose("train", ["train.epochs=2"]))).plain()
    folder = tmp_path / "run"
    assert training_state(folder, s) == "new"
    folder.mkdir()
    (folder / "last.pt").write_bytes(b"x")
    assert training_state(folder, s) == "partial"  # killed before its first metrics.json
    (folder / "metrics.json").write_text(json.dumps({"settings": s, "epochs_done": 1}))
    assert training_state(folder, s) == "partial"
    (folder / "metrics.json").write_text(json.dumps({"settings": s, "epochs_done": 2}))
    assert training_state(folder, s) == "finished"
    other = {**s, "batch_size": 16}
    with pytest.raises(SahError, match=r"other settings \(there vs now: batch_size 64 vs 16\)"):
        training_state(folder, other)
    (folder / "metrics.json").write_text("{")
    with pytest.raises(SahError, match="unreadable"):
        training_state(folder, s)


def test_shipped_d16_is_reused_only_with_its_training_settings(tmp_path):
    out = tmp_path / "study"
    plan = plan_study("model-size", [], out, compose)
    assert [(r.key, r.source) for r in plan.rows] == [("d8", "trained"), ("d16", "shipped"), ("d32", "trained")]
    d16 = plan.sim_cfgs["d16"]
    assert d16.model.checkpoint == "builtin:d16_mini.pt" and d16.planner.model.feature_dim == 16
    assert plan.sim_cfgs["d8"].model.checkpoint == str(out / "train" / "d8" / "model.pt")
    assert plan.sim_cfgs["d8"].out == str(out / "sim" / "d8") and plan.sim_cfgs["d32"].model.feature_dim == 32
    assert [r.key for r in plan_study("dataset-size", [], out, compose).rows] == [
        "mini", "mini_singapore", "mini_singapore_boston"]
    assert plan_study("dataset-size", [], out, compose).rows[0].source == "shipped"
    # one pass over the shipped run's 14,342 training windows at batch 64 is 225 steps: the same training
    assert plan_study("dataset-size", ["train.steps_per_epoch=225"], out, compose).rows[0].source == "shipped"
    assert plan_study("model-size", ["train.steps_per_epoch=225"], out, compose).rows[1].source == "shipped"
    # another step budget, another seed or no reuse: trained like the others
    for ov in (["train.steps_per_epoch=100"], ["train.steps_per_epoch=225", "train.batch_size=32"], ["seed=1"],
               ["study.reuse_shipped=false"]):
        assert plan_study("model-size", ov, out, compose).rows[1].source == "trained", ov
    assert not out.exists()  # planning writes nothing


# --- bad input through the CLI ----------------------------------------------------------------------

@pytest.mark.parametrize("args, text", [
    ([], "needs a study name first: one of model-size, dataset-size"),
    (["model"], "unknown study 'model'; valid: model-size, dataset-size"),
    (["train.epochs=1"], "needs a study name first"),
    (["model-size", "study.model_size.models=[d8,d12]"], "study.model_size.models: unknown 'd12'; valid: d8, d16, d32"),
    (["dataset-size", "study.dataset_size.datasets=[mini,boston]"], "unknown 'boston'"),
    (["dataset-size", "study.dataset_size.model=d64"], "unknown 'd64'"),
    (["model-size", "study.model_size.models=[]"], "is empty"),
    (["model-size", "model=d8"], "no model= override"),
    (["model-size", "planner=idm"], "no planner= override"),
    (["model-size", "study.checkpoints.d8=/no/such.pt"], "diffusion checkpoint /no/such.pt not found"),
    (["model-size", "study.model_size.models=[d16]", "study.checkpoints.d8=/x.pt"], "d8 is not among"),
    (["dataset-size", "study.checkpoints.d16=/x.pt"], "applies to model-size"),
    (["model-size", "study.checkpoint=middle"], "study.checkpoint must be best or last"),
    (["model-size", "study.reuse_shipped=maybe"], "study.reuse_shipped must be true or false"),
    (["model-size", "split=mini"], "training log pool"),
    (["model-size", "train.epochs=-1"], "train.epochs must be >= 0"),
    (["model-size", "train.nope=1"], "nope"),
    (["model-size", "max_steps=0"], "max_steps must be >= 1"),
    (["dataset-size", "split.limit=0"], "split.limit must be >= 1"),
])
def test_bad_input_is_one_line_exit_2_before_any_work(args, text, tmp_path, capsys):
    cache = tmp_path / "cache"
    cache.mkdir()
    out = tmp_path / "study"
    assert main(["study", *args, f"cache_dir={cache}", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert text in err and err.startswith("error: ") and err.count("\n") == 1, err
    assert not out.exists() and list(cache.iterdir()) == []


def test_split_flag_out_that_is_a_file_and_a_given_checkpoint_of_another_model(tmp_path, capsys):
    assert main(["study", "--split", "mini", "model-size", "--out", str(tmp_path / "s")]) == 2
    assert "split 'mini' is a training log pool" in capsys.readouterr().err
    file = tmp_path / "taken"
    file.write_text("x")
    assert main(["study", "model-size", "--out", str(file)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert main(["study", "model-size", "study.checkpoints.d8=builtin:d16_mini.pt", "--out",
                 str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "does not match model=d8: feature_dim 16 (expected 8)" in err and err.count("\n") == 1


# --- tiny end-to-end runs -----------------------------------------------------------------------------

@dataclass
class Log:
    id: str
    ego: np.ndarray


def _ego(speed: float, yaw_rate: float, rows: int = 171) -> np.ndarray:
    """A logged ego state [rows, 11] at 0.1 s: constant speed and yaw rate (Euler steps)."""
    ego = np.zeros((rows, EGO_STATE_DIM))
    yaw = yaw_rate * 0.1 * np.arange(rows)
    ego[:, StateIdx.X] = np.concatenate([[0.0], np.cumsum(speed * 0.1 * np.cos(yaw[:-1]))])
    ego[:, StateIdx.Y] = np.concatenate([[0.0], np.cumsum(speed * 0.1 * np.sin(yaw[:-1]))])
    ego[:, StateIdx.YAW] = yaw
    ego[:, StateIdx.VX] = speed
    ego[:, StateIdx.AY] = speed * yaw_rate
    ego[:, StateIdx.YAW_RATE] = yaw_rate
    return ego


def fake_load_dataset(name, cache_dir=None, per_type=None, val_every=10, workers=None, progress=None):
    """A Dataset for ``name`` from hand-made logs: 10 logs per pool (each pool's own speeds)."""
    pools = ds.dataset_pools(name)
    trains, vals = [], []
    for k, pool in enumerate(pools):
        logs = [Log(f"{pool}/fake/{i:03d}", _ego(3.0 + k + 0.8 * i, (-0.1, 0.0, 0.1)[i % 3])) for i in range(10)]
        tr_ws, va_ws = ds.split_by_log(ds.windows_from_logs(logs, stride=10), val_every)
        trains.append(tr_ws)
        vals.append(va_ws)
    return ds.Dataset(name, pools, ds.WindowSet.concat(trains), ds.WindowSet.concat(vals), ds.DATASET_VERSION,
                      "test", "fake")


@pytest.fixture
def fake_pools(monkeypatch):
    monkeypatch.setattr(tr, "load_dataset", fake_load_dataset)


@pytest.fixture
def one_torch_thread():
    """One torch thread while the test runs (the process worker gives each worker one)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


#: a few training steps of the real models; SAH-Drive on 2 interplan scenarios for 3 steps, 32 proposals
TINY_TRAIN = ["train.epochs=1", "train.steps_per_epoch=2", "train.batch_size=8", "train.val_windows=4",
              "train.val_samples=8", "train.val_loss_windows=16", "train.threads=1", "train.warmup_steps=0"]
TINY_SIM = ["split=interplan", "split.per_type=1", "split.limit=2", "max_steps=3", "worker=sequential",
            "planner.regulator.n_init=32", "planner.regulator.n_max=32"]


def _stamps(paths) -> dict:
    return {p: p.stat().st_mtime_ns for p in paths}


def test_model_size_end_to_end_interrupted_and_resumed(small_interplan, cache_dir, tmp_path, fake_pools,
                                                       one_torch_thread, monkeypatch):
    out = tmp_path / "ms"
    args = ["study", "model-size", *TINY_TRAIN, *TINY_SIM, f"cache_dir={cache_dir}", "--out", str(out)]
    real_train = tr.train
    trained: list[str] = []

    def interrupt_second(s, run_dir, data, console=None, on_epoch=None):
        trained.append(Path(run_dir).name)
        if len(trained) == 2:
            raise KeyboardInterrupt  # Ctrl-C while d16 trains
        return real_train(s, run_dir, data, console=console, on_epoch=on_epoch)

    monkeypatch.setattr(tr, "train", interrupt_second)
    assert main(args) == 130
    assert trained == ["d8", "d16"] and (out / "train/d8/model.pt").is_file()
    assert len(pd.read_parquet(out / "sim/d8/results.parquet")) == 2 and not (out / "sim/d16").exists()
    partial = pd.read_csv(out / "study.csv")
    assert list(partial["model"]) == ["d8"] and "Not finished yet" in (out / "study.md").read_text()
    kept = _stamps([out / "train/d8/last.pt", out / "train/d8/model.pt", *sorted(out.glob("sim/d8/rows/*.json"))])

    # the rerun trains d16 and d32 only, and does not touch d8's checkpoint or simulated rows
    trained.clear()
    monkeypatch.setattr(tr, "train", lambda *a, **k: (trained.append(Path(a[1]).name), real_train(*a, **k))[1])
    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(args) == 0
    assert trained == ["d16", "d32"]
    assert _stamps(kept) == kept
    t = pd.read_csv(out / "study.csv")
    assert list(t["model"]) == ["d8", "d16", "d32"] and list(t["feature_dim"]) == [8, 16, 32]
    assert list(t["parameters"]) == [143043, 283523, 581379]
    assert list(t["source"]) == ["trained"] * 3 and list(t["steps"]) == [2, 2, 2] and list(t["scenarios"]) == [2] * 3
    for m, mb in zip(("d8", "d16", "d32"), t["checkpoint_mb"]):
        assert mb == pytest.approx((out / "train" / m / "model.pt").stat().st_size / 1e6, abs=1e-4)
    assert t["checkpoint_mb"].is_monotonic_increasing
    assert list(t.columns)[len(INFO_COLUMNS["model-size"]):] == ["interPlan", "construction_zone", "accident_zone"]
    md = (out / "study.md").read_text()
    assert buf.getvalue() in md and buf.getvalue().startswith("| Model | Feature dim | Parameters | Checkpoint (MB) |")
    assert "| d32 | 32 | 581,379 |" in buf.getvalue() and "train.epochs=1 x 2 steps per epoch" in md
    assert "Not finished" not in md and (out / "study.png").stat().st_size > 10_000
    for m in ("d8", "d16", "d32"):
        res = pd.read_parquet(out / "sim" / m / "results.parquet")
        assert (res["status"] == "ok").all() and (res["steps"] == 3).all()
        assert (res["planner"] == "sah_drive").all()
        cfg = (out / "sim" / m / "config.yaml").read_text()
        assert f"checkpoint: {out / 'train' / m / 'model.pt'}" in cfg

    # a third run trains nothing and simulates nothing again
    trained.clear()
    every = _stamps([*out.glob("train/*/*.pt"), *out.glob("sim/*/rows/*.json")])
    with redirect_stdout(io.StringIO()) as again:
        assert main(args) == 0
    assert trained == [] and _stamps(every) == every and again.getvalue() == buf.getvalue()


def test_dataset_size_end_to_end(small_interplan, cache_dir, tmp_path, fake_pools, one_torch_thread):
    out = tmp_path / "ds"
    args = ["study", "dataset-size", *TINY_TRAIN, *TINY_SIM, "dataset.per_type=1", f"cache_dir={cache_dir}",
            "--out", str(out)]
    with redirect_stdout(io.StringIO()) as buf:
        assert main(args) == 0
    t = pd.read_csv(out / "study.csv")
    assert list(t["dataset"]) == ["mini", "mini_singapore", "mini_singapore_boston"]
    assert list(t["model"]) == ["d16"] * 3 and list(t["parameters"]) == [283523] * 3
    # the fake pools have 10 logs each (9 training + 1 validation), 8 windows a log at stride 10
    assert list(t["logs"]) == [10, 20, 30] and list(t["train_windows"]) == [72, 144, 216]
    assert list(t["windows"]) == [80, 160, 240]
    assert list(t["train_windows"]) == [len(fake_load_dataset(d).train) for d in t["dataset"]]
    # not the generated pools' sizes at per_type=1 (14 / 13 / 11 logs): only the totals are stated
    assert list(t["log_pools"]) == ["mini: 10 logs", "mini+singapore: 20 logs", "mini+singapore+boston: 30 logs"]
    md = buf.getvalue().splitlines()
    assert md[0].startswith("| Dataset | Windows | Log pools | interPlan |")
    assert md[2].startswith("| mini | 80 | mini: 10 logs |")
    assert "dataset.per_type=1" in (out / "study.md").read_text()
    assert all((out / "train" / d / "model.pt").is_file() for d in t["dataset"])
