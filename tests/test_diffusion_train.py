"""Diffusion training: windows and frames, augmentation, validation split, `sah train`, checkpoints.

Everything runs on hand-made ego logs (no pool generation) and tiny models, so the file is fast.
"""

from __future__ import annotations

import io
import json
import math
import warnings
from contextlib import redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from sah_cli.cli.main import compose, main
from sah_cli.planners.diffusion import dataset as ds
from sah_cli.planners.diffusion import train as tr
from sah_cli.planners.diffusion.checkpoint import (
    export_checkpoint,
    load_checkpoint,
    propose,
    read_checkpoint,
    resolve_checkpoint,
)
from sah_cli.planners.diffusion.features import (
    HISTORY_FRAMES,
    HISTORY_ROWS,
    HISTORY_SPACING_S,
    frame_features,
    history_features,
    prev2_poses,
)
from sah_cli.planners.diffusion.sampler import FUTURE_DT_S, finite_mask
from sah_cli.types import EGO_STATE_DIM, SahError, StateIdx

torch.set_num_threads(2)

LOG_ROWS = 171  # 2 s history + 15 s at 0.1 s, as the pools


@dataclass
class FakeLog:
    id: str
    ego: np.ndarray


def ego_log(speed: float, yaw_rate: float = 0.0, accel: float = 0.0, start=(12.0, -3.0, 0.7),
            rows: int = LOG_ROWS) -> np.ndarray:
    """An ego log [rows, 11] at 0.1 s: constant yaw rate and acceleration (speed floored at 0)."""
    t = np.arange(rows) * 0.1
    v = np.maximum(speed + accel * t, 0.0)
    yaw = start[2] + yaw_rate * t
    # exact integration for the straight case, midpoint rule otherwise
    vm = np.concatenate([[0.0], 0.5 * (v[1:] + v[:-1])]) * 0.1
    ym = np.concatenate([[yaw[0]], 0.5 * (yaw[1:] + yaw[:-1])])
    ego = np.zeros((rows, EGO_STATE_DIM))
    ego[:, StateIdx.X] = start[0] + np.cumsum(vm * np.cos(ym))
    ego[:, StateIdx.Y] = start[1] + np.cumsum(vm * np.sin(ym))
    ego[:, StateIdx.YAW] = (yaw + np.pi) % (2 * np.pi) - np.pi
    ego[:, StateIdx.VX] = v
    ego[:, StateIdx.AX] = np.where(v > 0, accel, 0.0)
    ego[:, StateIdx.AY] = v * yaw_rate
    ego[:, StateIdx.YAW_RATE] = yaw_rate
    return ego


def fake_logs(n: int = 20) -> list[FakeLog]:
    """Straight, left- and right-turning, accelerating and braking logs."""
    logs = []
    for k in range(n):
        speed = 4.0 + (k % 5) * 2.5
        yaw_rate = (0.0, 0.12, -0.12, 0.05)[k % 4]
        accel = (0.0, 0.5, -0.4)[k % 3]
        logs.append(FakeLog(f"mini/fake/{k:03d}", ego_log(speed, yaw_rate, accel, start=(k * 3.0, -k, 0.3 * k))))
    return logs


def fake_dataset(n: int = 20) -> ds.Dataset:
    ws = ds.windows_from_logs(fake_logs(n), stride=5)
    train, val = ds.split_by_log(ws, 10)
    return ds.Dataset("mini", ("mini",), train, val, ds.DATASET_VERSION, "test", "fake")


# --- windows and frames ----------------------------------------------------------------------------

def test_window_counts_and_shapes():
    h, f, now = ds.cut_windows(ego_log(8.0))
    assert h.shape == (71, HISTORY_FRAMES, 7) and f.shape == (71, 16, 3)
    assert now[0] == HISTORY_ROWS - 1 == 20 and now[-1] == LOG_ROWS - 1 - 80 == 90
    ws = ds.windows_from_logs([FakeLog("a", ego_log(5.0)), FakeLog("b", ego_log(6.0))])
    assert len(ws) == 142 and ws.log_ids == ["a", "b"] and ws.log_index.tolist() == [0] * 71 + [1] * 71
    assert HISTORY_SPACING_S == FUTURE_DT_S == 0.5


def test_straight_constant_speed_frame_conventions():
    v = 8.0
    h, f, _ = ds.cut_windows(ego_log(v, start=(100.0, 50.0, 2.5)))
    feats = frame_features(torch.from_numpy(h))
    t_hist = np.array([-2.0, -1.5, -1.0, -0.5, 0.0])
    np.testing.assert_allclose(feats[..., 0], np.broadcast_to(v * t_hist, (71, 5)), atol=1e-9)  # behind: x < 0
    np.testing.assert_allclose(feats[..., 1:3], 0.0, atol=1e-9)
    np.testing.assert_allclose(feats[..., 3], v, atol=1e-12)
    np.testing.assert_allclose(feats[..., 4:], 0.0, atol=1e-12)
    t_fut = np.arange(1, 17) * 0.5
    np.testing.assert_allclose(f[..., 0], np.broadcast_to(v * t_fut, (71, 16)), atol=1e-9)  # ahead: x = v t
    np.testing.assert_allclose(f[..., 1:], 0.0, atol=1e-9)  # y = 0, heading 0
    np.testing.assert_allclose(prev2_poses(feats)[0], [[-v * 0.5, 0, 0], [0, 0, 0]], atol=1e-9)


def test_turning_log_velocities_are_in_the_current_frame():
    h, f, _ = ds.cut_windows(ego_log(10.0, yaw_rate=0.2))
    feats = frame_features(torch.from_numpy(h))
    # body-frame velocity (vx, 0) of an older frame points along that frame's heading in today's frame
    np.testing.assert_allclose(torch.atan2(feats[..., 4], feats[..., 3]), feats[..., 2], atol=1e-9)
    np.testing.assert_allclose(feats[:, 0, 2], -0.4, atol=1e-9)  # 2 s ago the heading was 0.4 rad less
    assert (f[:, -1, 1] > 2.0).all()  # a left turn ends > 2 m to the left


def test_history_features_match_between_dataset_and_planner_paths():
    logs = fake_logs(4)
    ws = ds.windows_from_logs(logs)
    for i in (0, 37, 70, 71 + 12, 3 * 71 + 50):
        log = logs[int(ws.log_index[i])].ego
        n = int(ws.now_row[i])
        planner = history_features(log[n - HISTORY_ROWS + 1: n + 1])  # the simulator's [21, 11] history
        np.testing.assert_allclose(planner, frame_features(ws.hist_states[i]).numpy(), atol=1e-9)
        # a longer buffer gives the same features (only the last 21 rows count)
        np.testing.assert_allclose(history_features(log[max(n - 40, 0): n + 1]), planner, atol=1e-12)
    assert history_features(torch.from_numpy(logs[0].ego[:21])).shape == (5, 7)
    frozen = logs[0].ego[:21].copy()
    frozen.flags.writeable = False  # the simulator's PlannerInput arrays are read-only
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_allclose(history_features(frozen), history_features(logs[0].ego[:21]))
    short = history_features(logs[0].ego[:3])  # padded by repeating the first row
    assert short.shape == (5, 7) and np.isfinite(short).all()


# --- augmentation ----------------------------------------------------------------------------------

def test_augmentation_keeps_origin_and_ramps_back_to_the_log():
    ws = ds.windows_from_logs(fake_logs(6), stride=7)
    g = torch.Generator().manual_seed(3)
    h2, f2, off = ds.augment(ws.hist_states, ws.future, g, p=1.0)
    moving = (ws.future[:, -1, :2].norm(dim=-1) >= ds.AUG_MIN_END_M)
    assert moving.any() and (off[moving].abs().sum(dim=-1) > 0).all()
    assert (off[:, 0] >= 0).all() and (off[:, 0] <= 2).all() and (off[:, 1].abs() <= 2).all()
    assert (off[:, 2].abs() <= 0.25).all()
    torch.testing.assert_close(h2[:, -1, :3], torch.zeros_like(h2[:, -1, :3]), atol=1e-12, rtol=0)
    # back in the logged frame: the 8 s pose is the logged one, the oldest history frame too
    from sah_cli.geometry import to_global

    for i in range(len(ws)):
        o = off[i].numpy()
        np.testing.assert_allclose(to_global(f2[i, -1].numpy(), o), ws.future[i, -1].numpy(), atol=1e-9)
        np.testing.assert_allclose(to_global(h2[i, 0, :3].numpy(), o), ws.hist_states[i, 0, :3].numpy(), atol=1e-9)
        # intermediate poses carry part of the offset (ramp)
        mid = to_global(f2[i, 7].numpy(), o) - ws.future[i, 7].numpy()
        np.testing.assert_allclose(mid[:2], (1 - 8 / 16) * o[:2], atol=1e-9)
    torch.testing.assert_close(h2[..., 3:], ws.hist_states[..., 3:])  # body-frame velocities kept
    # deterministic with the same generator, identity with p = 0
    h3, f3, _ = ds.augment(ws.hist_states, ws.future, torch.Generator().manual_seed(3), p=1.0)
    torch.testing.assert_close(f3, f2)
    h0, f0, off0 = ds.augment(ws.hist_states, ws.future, g, p=0.0)
    assert (off0 == 0).all()
    torch.testing.assert_close(f0, ws.future)


def test_augmentation_skips_standing_ego():
    ws = ds.windows_from_logs([FakeLog("stop", ego_log(0.0))])
    _, f2, off = ds.augment(ws.hist_states, ws.future, torch.Generator().manual_seed(0), p=1.0)
    assert (off == 0).all()
    torch.testing.assert_close(f2, ws.future)


# --- validation split and cache --------------------------------------------------------------------

def test_validation_split_is_by_log_and_deterministic():
    ws = ds.windows_from_logs(fake_logs(25), stride=10)
    train, val = ds.split_by_log(ws, 10)
    assert val.log_ids == ["mini/fake/009", "mini/fake/019"]
    assert not set(train.log_ids) & set(val.log_ids) and len(train) + len(val) == len(ws)
    assert len(train.log_ids) == 23 and int(train.log_index.max()) == 22
    train2, val2 = ds.split_by_log(ds.windows_from_logs(fake_logs(25), stride=10), 10)
    torch.testing.assert_close(val2.future, val.future)
    assert train2.log_ids == train.log_ids
    with pytest.raises(SahError, match="val_every"):
        ds.split_by_log(ws, 1)


def test_window_cache_is_keyed_and_rebuilt_when_stale(tmp_path, monkeypatch):
    import sah_cli.scenario.io as sio
    import sah_cli.scenario.splits as splits

    logs = {f"mini/t/{k:03d}": FakeLog(f"mini/t/{k:03d}", ego_log(5.0 + k)) for k in range(3)}
    rows = [{"id": i, "digest": "d0"} for i in logs]
    loads = []
    monkeypatch.setattr(splits, "ensure_split", lambda spec, cache, workers=None, progress=None: rows)
    monkeypatch.setattr(sio, "load_scenario", lambda path: loads.append(path) or logs[
        "mini/t/" + Path(path).stem.split("__")[1]])
    monkeypatch.setattr(splits, "cache_file", lambda cache, sid: Path(cache) / f"x__{sid.split('/')[-1]}.mcap")
    ws, _ = ds.pool_windows("mini", tmp_path)
    assert len(ws) == 3 * 71 and len(loads) == 3
    assert ds.window_cache_file(tmp_path, "mini", None).exists()
    ws2, _ = ds.pool_windows("mini", tmp_path)  # from the cache: no scenario read
    assert len(loads) == 3
    torch.testing.assert_close(ws2.future, ws.future)
    rows[0]["digest"] = "d1"  # a regenerated log: stale cache, rebuilt
    ds.pool_windows("mini", tmp_path)
    assert len(loads) == 6
    with pytest.raises(SahError, match="not a training pool"):
        ds.pool_windows("val14", tmp_path)


def test_normalization_fit_floors_constant_features():
    norm = tr.fit_normalization(fake_dataset().train)
    assert (norm.hist_std[-1, :3] == 1).all() and (norm.hist_mean[-1, :3] == 0).all()  # current pose = origin
    assert (norm.action_scale > 0).all() and norm.action_scale.dtype == torch.float64


# --- training, CLI, checkpoints --------------------------------------------------------------------

TINY = ["model=d8", "model.num_layers=1", "model.ffn_dim=32", "train.batch_size=8", "train.steps_per_epoch=2",
        "train.val_windows=4", "train.val_samples=8", "train.val_loss_windows=16", "train.threads=2"]


@pytest.fixture
def fake_data(monkeypatch):
    data = fake_dataset()
    monkeypatch.setattr(tr, "load_dataset", lambda *a, **k: data)
    return data


def _run(*args) -> tuple[int, str]:
    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["train", *args])
    return rc, buf.getvalue()


class Interrupt(Exception):
    pass


def _stop_after_first_epoch(metrics):
    raise Interrupt


def test_tiny_training_run_writes_outputs_and_resumes(fake_data, tmp_path, capsys):
    from omegaconf import OmegaConf

    out = tmp_path / "run"
    settings = tr.parse_settings(OmegaConf.to_container(compose("train", [*TINY, "train.epochs=2"]), resolve=True))
    with pytest.raises(Interrupt):  # a 2-epoch run killed after its first epoch
        tr.train(settings, out, fake_data, on_epoch=_stop_after_first_epoch)
    for name in ("last.pt", "best.pt", "metrics.json", "train_curve.png"):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    for key in ("parameters", "train_windows", "val_windows", "min_ade", "min_fde", "cv_ade",
                "lateral_frac_samples", "lateral_frac_data"):
        assert key in m and m[key] is not None, key
    assert m["train_windows"] == len(fake_data.train) and m["val_windows"] == len(fake_data.val)
    assert m["epochs_done"] == 1 and m["global_steps"] == 2 and math.isfinite(m["min_ade"])
    ckpt = read_checkpoint(out / "last.pt")
    assert {"model", "optimizer", "history"} <= set(ckpt["train_state"]) and ckpt["dataset"]["name"] == "mini"
    assert set(ckpt["normalization"]) == {"hist_mean", "hist_std", "action_scale"}
    # `sah train` with the same --out resumes from last.pt automatically: only epoch 2 runs ...
    rc, stdout = _run(*TINY, "train.epochs=2", "--out", str(out))
    assert rc == 0 and stdout.strip().endswith("best.pt")
    assert "resuming" in capsys.readouterr().err
    m2 = json.loads((out / "metrics.json").read_text())
    assert m2["epochs_done"] == 2 and m2["global_steps"] == 4 and [h["epoch"] for h in m2["history"]] == [1, 2]
    # ... and ends exactly where an uninterrupted run ends (seeded, deterministic)
    rc, _ = _run(*TINY, "train.epochs=2", "--out", str(tmp_path / "straight"))
    a = read_checkpoint(out / "last.pt")["state_dict"]
    b = read_checkpoint(tmp_path / "straight" / "last.pt")["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    # a finished run is not retrained; a run folder of another model is not resumed silently
    assert _run(*TINY, "train.epochs=2", "--out", str(out))[0] == 0
    assert json.loads((out / "metrics.json").read_text())["global_steps"] == 4
    rc, _ = _run(*TINY, "model.feature_dim=16", "train.epochs=3", "--out", str(out))
    assert rc == 2 and "holds a run of" in capsys.readouterr().err
    assert _run(*TINY, "train.epochs=1", "train.resume=false", "--out", str(out))[0] == 0  # start over
    assert json.loads((out / "metrics.json").read_text())["global_steps"] == 2


def test_dry_run_prints_parameters_and_sizes(fake_data, tmp_path):
    rc, stdout = _run("model=d8", "--dry-run", "--out", str(tmp_path / "dry"))
    assert rc == 0
    assert "parameters: 143043" in stdout
    assert f"train_windows: {len(fake_data.train)}" in stdout and f"val_windows: {len(fake_data.val)}" in stdout
    assert not (tmp_path / "dry").exists()


@pytest.mark.parametrize(("args", "message"), [
    (["model=d64"], "unknown model 'd64'; valid: d16, d32, d8"),
    (["dataset=tiny"], "unknown dataset 'tiny'"),
    (["train.epochs=-1"], "train.epochs must be >= 0"),
    (["train.batch_size=0"], "train.batch_size must be >= 1"),
    (["train.lr=0"], "train.lr must be > 0"),
    (["train.resume=maybe"], "train.resume must be"),
])
def test_bad_config_is_a_one_line_error(args, message, capsys):
    assert main(["train", *args, "--out", "/tmp/never-written"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_config_defaults():
    cfg = compose("train", [])
    assert cfg.model.name == "d16" and cfg.dataset.name == "mini" and cfg.model.checkpoint == "builtin:d16_mini.pt"
    assert cfg.train.weight_decay == 5e-4 and cfg.model.sample_steps == 5
    assert compose("train", ["model=d32"]).model.checkpoint is None
    assert compose("train", ["dataset=mini_singapore_boston"]).dataset.name == "mini_singapore_boston"
    assert ds.DATASETS["mini_singapore"] == ("mini", "singapore")


@pytest.fixture
def tiny_checkpoint(fake_data, tmp_path):
    out = tmp_path / "ck"
    assert _run(*TINY, "train.epochs=1", "--out", str(out))[0] == 0
    return out / "best.pt"


def test_checkpoint_loads_and_proposes(tiny_checkpoint, tmp_path):
    model, meta = load_checkpoint(tiny_checkpoint, expect={"feature_dim": 8, "num_layers": 1})
    assert meta.model_name == "d8" and meta.sample_steps == 5 and meta.dataset["name"] == "mini"
    assert not model.training and meta.action_scale.shape == (3,)
    hist = ego_log(9.0, 0.1)[:21]
    p1 = propose(model, meta, hist, 16, generator=torch.Generator().manual_seed(5))
    p2 = propose(model, meta, hist, 16, generator=torch.Generator().manual_seed(5))
    assert p1.shape == (16, 16, 3) and p1.dtype == torch.float64 and finite_mask(p1).all()
    torch.testing.assert_close(p1, p2)
    slim = export_checkpoint(tiny_checkpoint, tmp_path / "slim.pt")
    assert "train_state" not in read_checkpoint(slim) and slim.stat().st_size < tiny_checkpoint.stat().st_size
    torch.testing.assert_close(propose(*load_checkpoint(slim), hist, 16, generator=torch.Generator().manual_seed(5)),
                               p1)


def _one_line_error(fn, match: str) -> str:
    with pytest.raises(SahError, match=match) as info:
        fn()
    text = str(info.value)
    assert "\n" not in text
    return text


def test_checkpoint_errors_say_how_to_train_one(tiny_checkpoint, tmp_path):
    how = "sah train model=d16 dataset=mini --out outputs/train/d16_mini"
    assert how in _one_line_error(lambda: load_checkpoint(tmp_path / "nope.pt"), "not found")
    assert "sah train model=d32" in _one_line_error(lambda: load_checkpoint(None, model_name="d32"),
                                                    "no diffusion checkpoint configured")
    data = tiny_checkpoint.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    assert how in _one_line_error(lambda: load_checkpoint(tmp_path / "trunc.pt"), "truncated or corrupt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    _one_line_error(lambda: load_checkpoint(tmp_path / "junk.pt"), "truncated or corrupt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    _one_line_error(lambda: load_checkpoint(tmp_path / "other.pt"), "not a sah diffusion checkpoint")
    text = _one_line_error(lambda: load_checkpoint(tiny_checkpoint, expect={"feature_dim": 16}), "does not match")
    assert "feature_dim 8 (expected 16)" in text and how in text
    payload = read_checkpoint(tiny_checkpoint)
    payload["model_config"]["num_layers"] = 2  # weights of a 1-layer model
    torch.save(payload, tmp_path / "bad.pt")
    _one_line_error(lambda: load_checkpoint(tmp_path / "bad.pt"), "does not fit its model config")
    assert resolve_checkpoint("builtin:d16_mini.pt").name == "d16_mini.pt"


def test_shipped_default_checkpoint():
    path = resolve_checkpoint(compose("train", []).model.checkpoint)
    assert path.is_file() and path.stat().st_size < 4 * 2**20
    model, meta = load_checkpoint(path, expect=compose("train", []).model)
    assert meta.model_name == "d16" and meta.dataset["name"] == "mini"
    assert meta.metrics["min_ade"] <= 0.7 * meta.metrics["cv_ade"]
    ratio = meta.metrics["lateral_frac_samples"] / meta.metrics["lateral_frac_data"]
    assert 1 / 1.5 <= ratio <= 1.5


@pytest.mark.parametrize("prediction", ["v", "epsilon"])
def test_wrapper_turns_the_network_target_into_epsilon(prediction, monkeypatch):
    from sah_cli.planners.diffusion.features import NormalizedDenoiser, Normalization
    from sah_cli.planners.diffusion.model import DiffusionProposalModel, ModelConfig
    from sah_cli.planners.diffusion.schedule import NoiseSchedule

    sched = NoiseSchedule()
    wrapper = NormalizedDenoiser(DiffusionProposalModel(ModelConfig(feature_dim=8, num_layers=1, ffn_dim=16)),
                                 Normalization.identity(), prediction, sched.alpha_bars)
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(4, 16, 3, generator=g), torch.randn(4, 16, 3, generator=g)
    t = torch.tensor([0, 19, 79, 99])
    xt = sched.add_noise(x0, eps, t)
    # a perfect network returns its target; the wrapper must then hand the sampler the true epsilon
    monkeypatch.setattr(wrapper, "network", lambda h, x, tt: wrapper.target(x0, eps, tt))
    torch.testing.assert_close(wrapper(torch.zeros(4, 5, 7), xt, t), eps, atol=1e-4, rtol=1e-4)
    # and the sampler's x0 estimate recovers x0 even at t = 99 (where 1 / sqrt(alpha_bar) ~ 2000)
    if prediction == "v":
        x0_hat = sched.predict_x0(xt, wrapper(torch.zeros(4, 5, 7), xt, t), t)
        torch.testing.assert_close(x0_hat[:3], x0[:3], atol=1e-3, rtol=1e-3)
        torch.testing.assert_close(x0_hat[3], x0[3], atol=2e-2, rtol=0)  # float32 rounding / sqrt(ab_99)
