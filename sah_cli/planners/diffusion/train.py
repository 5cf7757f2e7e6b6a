"""Training loop of the diffusion proposal model (``sah train``): epsilon-MSE, AdamW, validation, checkpoints.

One epoch is one shuffled pass over the training windows (or ``train.steps_per_epoch`` batches).
A batch is augmented (``dataset.augment``), turned into model inputs with the planner's feature
code (``features.frame_features``), its future turned into standardised Verlet actions
(``sampler.to_actions`` with the fitted per-channel ``action_scale``), noised at t ~ U{0..T-1}
with the cosine schedule, and the network regresses ``v`` (``model.prediction=v``, default) or the
noise (``epsilon``, the reference) with a plain MSE; ``features.NormalizedDenoiser`` hands the
sampler epsilon either way. AdamW, linear warm-up, then constant or cosine-decayed learning rate.

Validation after every epoch, on held-out logs:

* ``val_loss``: the training loss on up to ``train.val_loss_windows`` windows (fixed t and noise);
* on ``train.val_windows`` evenly spread validation windows, ``train.val_samples`` (64) proposals
  each, drawn with the sampler at the model's default DDIM steps and eta, with the same noise
  every epoch: ``min_ade`` / ``min_fde`` (best sample per window, averaged), ``cv_ade``
  (constant-velocity extrapolation of the current velocity), ``lateral_frac_samples`` (fraction of
  samples whose |lateral offset at 8 s| > 2 m) and ``lateral_frac_data`` (the same for the logged
  futures of those windows); non-finite samples are dropped and counted (``nonfinite_samples``).

Determinism: the model init, every epoch's shuffle / augmentation / noise / dropout and the
validation noise come from generators seeded by ``seed`` (and the epoch), so a run resumed from
``last.pt`` continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from sah_cli.planners.diffusion.checkpoint import build_payload, read_checkpoint, save_checkpoint
from sah_cli.planners.diffusion.dataset import Dataset, WindowSet, augment, load_dataset
from sah_cli.planners.diffusion.features import (
    FUTURE_POSES,
    PREDICTIONS,
    NormalizedDenoiser,
    Normalization,
    frame_features,
    prev2_poses,
)
from sah_cli.planners.diffusion.model import DiffusionProposalModel, ModelConfig, count_parameters
from sah_cli.planners.diffusion.sampler import FUTURE_DT_S, from_actions, sample_actions, to_actions
from sah_cli.planners.diffusion.schedule import NoiseSchedule
from sah_cli.types import SahError

#: |lateral offset at 8 s| above which a trajectory counts as a lane change / turn [m].
LATERAL_THRESHOLD_M = 2.0
#: Acceptance of the issue: minADE at least this much below cv_ade, lateral fractions within this factor.
ACCEPT_ADE_REDUCTION = 0.30
ACCEPT_LATERAL_FACTOR = 1.5
#: Rows per sampler call during validation (windows x samples).
EVAL_BATCH_ROWS = 512


@dataclass(frozen=True)
class Settings:
    """Validated training settings (from the composed ``train`` config)."""

    model_name: str
    model_config: ModelConfig
    schedule_kind: str
    prediction: str
    clip_x0: float | None
    sample_steps: int
    eta: float
    dataset: str
    per_type: int | None
    val_every: int
    epochs: int
    batch_size: int
    lr: float
    weight_decay: float
    betas: tuple[float, float]
    lr_schedule: str
    warmup_steps: int
    grad_clip: float | None
    ema: float | None
    augment_p: float
    steps_per_epoch: int | None
    val_windows: int
    val_samples: int
    val_loss_windows: int
    threads: int | None
    resume: str
    seed: int

    def plain(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "model_config"}
        d["model_config"] = dataclasses.asdict(self.model_config)
        d["betas"] = list(self.betas)
        return d


def _num(cfg: Mapping, key: str, kind: type, minimum: float | None = None, allow_none: bool = False,
         exclusive: bool = False, where: str = "train"):
    value = cfg.get(key)
    if value is None:
        if allow_none:
            return None
        raise SahError(f"{where}.{key} must be set")
    try:
        if kind is int and (isinstance(value, bool) or float(value) != int(float(value))):
            raise ValueError
        value = kind(value)
    except (TypeError, ValueError):
        raise SahError(f"{where}.{key} must be {'an integer' if kind is int else 'a number'}, got {value!r}") from None
    if not math.isfinite(value):
        raise SahError(f"{where}.{key} must be finite, got {value}")
    if minimum is not None and (value <= minimum if exclusive else value < minimum):
        raise SahError(f"{where}.{key} must be {'>' if exclusive else '>='} {minimum:g}, got {value}")
    return value


def parse_settings(cfg: Mapping[str, Any]) -> Settings:
    """Validate the composed config (``model``, ``dataset``, ``train``, ``seed``); SahError on bad values."""
    model, data, train = cfg.get("model") or {}, cfg.get("dataset") or {}, cfg.get("train") or {}
    try:
        mcfg = ModelConfig(feature_dim=_num(model, "feature_dim", int, 4, where="model"),
                           num_layers=_num(model, "num_layers", int, 1, where="model"),
                           num_heads=_num(model, "num_heads", int, 1, where="model"),
                           ffn_dim=_num(model, "ffn_dim", int, 1, where="model"),
                           dropout=_num(model, "dropout", float, 0.0, where="model"),
                           T=_num(model, "T", int, 1, where="model"))
    except ValueError as exc:
        raise SahError(f"model: {exc}") from None
    kind = str(model.get("schedule", "cosine"))
    if kind not in ("cosine", "scaled_linear", "linear"):
        raise SahError(f"model.schedule must be cosine, scaled_linear or linear, got '{kind}'")
    prediction = str(model.get("prediction", "v"))
    if prediction not in PREDICTIONS:
        raise SahError(f"model.prediction must be {' or '.join(PREDICTIONS)}, got '{prediction}'")
    steps = _num(model, "sample_steps", int, 1, where="model")
    if steps > mcfg.T:
        raise SahError(f"model.sample_steps must be <= T = {mcfg.T}, got {steps}")
    lr_schedule = str(train.get("lr_schedule", "constant"))
    if lr_schedule not in ("constant", "cosine"):
        raise SahError(f"train.lr_schedule must be constant or cosine, got '{lr_schedule}'")
    resume = train.get("resume", "auto")
    resume = {True: "true", False: "false"}.get(resume, str(resume).lower())
    if resume not in ("auto", "true", "false"):
        raise SahError(f"train.resume must be auto, true or false, got '{resume}'")
    betas = train.get("betas", (0.9, 0.999))
    if len(betas) != 2 or not all(0.0 <= float(b) < 1.0 for b in betas):
        raise SahError(f"train.betas must be two numbers in [0, 1), got {list(betas)}")
    ema = _num(train, "ema", float, 0.0, allow_none=True)
    if ema is not None and not 0.0 < ema < 1.0:
        raise SahError(f"train.ema must be in (0, 1) or null, got {ema}")
    augment_p = _num(train, "augment_p", float, 0.0)
    if augment_p > 1.0:
        raise SahError(f"train.augment_p must be in [0, 1], got {augment_p}")
    from sah_cli.planners.diffusion.dataset import dataset_pools

    name = str(data.get("name", "mini"))
    dataset_pools(name)
    return Settings(
        model_name=str(model.get("name", f"d{mcfg.feature_dim}")), model_config=mcfg, schedule_kind=kind,
        prediction=prediction,
        clip_x0=_num(model, "clip_x0", float, 0.0, allow_none=True, exclusive=True, where="model"),
        sample_steps=steps, eta=_num(model, "eta", float, 0.0, where="model"),
        dataset=name, per_type=_num(data, "per_type", int, 1, allow_none=True, where="dataset"),
        val_every=_num(data, "val_every", int, 2, where="dataset"),
        epochs=_num(train, "epochs", int, 0), batch_size=_num(train, "batch_size", int, 1),
        lr=_num(train, "lr", float, 0.0, exclusive=True), weight_decay=_num(train, "weight_decay", float, 0.0),
        betas=(float(betas[0]), float(betas[1])), lr_schedule=lr_schedule,
        warmup_steps=_num(train, "warmup_steps", int, 0),
        grad_clip=_num(train, "grad_clip", float, 0.0, allow_none=True, exclusive=True),
        ema=ema, augment_p=augment_p,
        steps_per_epoch=_num(train, "steps_per_epoch", int, 1, allow_none=True),
        val_windows=_num(train, "val_windows", int, 1), val_samples=_num(train, "val_samples", int, 1),
        val_loss_windows=_num(train, "val_loss_windows", int, 1),
        threads=_num(train, "threads", int, 1, allow_none=True), resume=resume,
        seed=_num(cfg, "seed", int, 0, where="config"),
    )


# --- batches and metrics ---------------------------------------------------------------------------

def model_inputs(hist_states: torch.Tensor, future: torch.Tensor, action_scale: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """(history features ``[B, 5, 7]`` float32, standardised Verlet actions ``[B, 16, 3]`` float32)."""
    feats = frame_features(hist_states)
    actions = to_actions(future, prev2_poses(feats), scale=action_scale)
    return feats.float(), actions.float()


def fit_normalization(ws: WindowSet) -> Normalization:
    feats = frame_features(ws.hist_states)
    return Normalization.fit(feats, to_actions(ws.future, prev2_poses(feats), scale=1.0))


def diffusion_loss(model: NormalizedDenoiser, schedule: NoiseSchedule, feats: torch.Tensor, x0: torch.Tensor,
                   generator: torch.Generator | None) -> torch.Tensor:
    """MSE of the network's prediction (v or epsilon) at t ~ U{0..T-1}, noise from ``generator``."""
    t = torch.randint(0, schedule.T, (x0.shape[0],), generator=generator)
    eps = torch.randn(x0.shape, generator=generator)
    return F.mse_loss(model.network(feats, schedule.add_noise(x0, eps, t), t), model.target(x0, eps, t))


def eval_indices(n: int, k: int) -> torch.Tensor:
    """``min(n, k)`` indices spread evenly over ``range(n)`` (deterministic)."""
    if n <= k:
        return torch.arange(n)
    return torch.unique(torch.linspace(0, n - 1, k).round().long())


def cv_future(feats: torch.Tensor) -> torch.Tensor:
    """Constant-velocity extrapolation ``[B, 16, 2]`` of the current velocity (current frame)."""
    t = torch.arange(1, FUTURE_POSES + 1, dtype=feats.dtype) * FUTURE_DT_S
    return feats[:, -1, None, 3:5] * t[None, :, None]


@torch.no_grad()
def evaluate(model: NormalizedDenoiser, schedule: NoiseSchedule, norm: Normalization, ws: WindowSet,
             num_samples: int, steps: int, eta: float, seed: int, loss_windows: int = 0) -> dict:
    """Validation metrics of ``model`` on the windows ``ws`` (see the module docstring)."""
    n = len(ws)
    if n == 0:
        raise SahError("the validation set is empty (too few logs for dataset.val_every)")
    feats64 = frame_features(ws.hist_states)
    gen = torch.Generator().manual_seed(seed)
    per_call = max(1, EVAL_BATCH_ROWS // num_samples)
    ade, fde, lateral, nonfinite, windows_ok = [], [], 0, 0, 0
    for i in range(0, n, per_call):
        f = feats64[i:i + per_call]
        w = f.shape[0]
        hist = f.float().repeat_interleave(num_samples, dim=0)
        prev2 = prev2_poses(f).repeat_interleave(num_samples, dim=0)
        actions = sample_actions(model, schedule, hist, w * num_samples, steps, eta, gen)
        poses = from_actions(actions.double(), prev2, norm.action_scale).view(w, num_samples, FUTURE_POSES, 3)
        finite = torch.isfinite(poses.reshape(w, num_samples, -1)).all(dim=-1)
        nonfinite += int((~finite).sum())
        gt = ws.future[i:i + w, None, :, :2]
        dist = (poses[..., :2] - gt).norm(dim=-1)  # (w, S, 16)
        dist = torch.where(finite[..., None], dist, torch.full_like(dist, math.inf))
        ok = finite.any(dim=1)
        windows_ok += int(ok.sum())
        ade.append(dist.mean(dim=-1).amin(dim=1)[ok])
        fde.append(dist[..., -1].amin(dim=1)[ok])
        lateral += int(((poses[..., -1, 1].abs() > LATERAL_THRESHOLD_M) & finite).sum())
    cv = (cv_future(feats64) - ws.future[..., :2]).norm(dim=-1).mean()
    finite_samples = n * num_samples - nonfinite
    out = {
        "min_ade": float(torch.cat(ade).mean()) if windows_ok else math.nan,
        "min_fde": float(torch.cat(fde).mean()) if windows_ok else math.nan,
        "cv_ade": float(cv),
        "lateral_frac_samples": lateral / finite_samples if finite_samples else math.nan,
        "lateral_frac_data": float((ws.future[:, -1, 1].abs() > LATERAL_THRESHOLD_M).double().mean()),
        "nonfinite_samples": nonfinite,
        "val_eval_windows": n,
    }
    return out


@torch.no_grad()
def validation_loss(model: NormalizedDenoiser, schedule: NoiseSchedule, norm: Normalization, ws: WindowSet,
                    seed: int, batch: int = 1024) -> float:
    """The training loss on ``ws`` with fixed t and noise, in eval mode (no augmentation)."""
    was = model.training
    model.eval()
    gen = torch.Generator().manual_seed(seed + 1)
    total, count = 0.0, 0
    try:
        for i in range(0, len(ws), batch):
            feats, x0 = model_inputs(ws.hist_states[i:i + batch], ws.future[i:i + batch], norm.action_scale)
            total += float(diffusion_loss(model, schedule, feats, x0, gen)) * x0.shape[0]
            count += x0.shape[0]
    finally:
        model.train(was)
    return total / max(count, 1)


def acceptance(m: Mapping[str, Any]) -> dict:
    """The issue's acceptance checks on a metrics dict."""
    ade_ok = m["min_ade"] <= (1.0 - ACCEPT_ADE_REDUCTION) * m["cv_ade"]
    ls, ld = m["lateral_frac_samples"], m["lateral_frac_data"]
    lat_ok = ld > 0 and ls > 0 and max(ls / ld, ld / ls) <= ACCEPT_LATERAL_FACTOR
    return {"min_ade_30pct_below_cv": bool(ade_ok), "lateral_within_factor_1.5": bool(lat_ok)}


# --- the run ---------------------------------------------------------------------------------------

def _lr_at(s: Settings, step: int, total: int) -> float:
    warm = min(1.0, (step + 1) / s.warmup_steps) if s.warmup_steps else 1.0
    if s.lr_schedule == "cosine" and total > 0:
        return s.lr * warm * 0.5 * (1.0 + math.cos(math.pi * min(step, total) / total))
    return s.lr * warm


def _epoch_seed(seed: int, epoch: int, salt: int) -> int:
    return (seed * 1_000_003 + epoch * 7_919 + salt) % (2**63 - 1)


def _ema_update(ema: dict[str, torch.Tensor], model: torch.nn.Module, decay: float) -> None:
    for k, v in model.state_dict().items():
        if v.dtype.is_floating_point:
            ema[k].mul_(decay).add_(v.detach(), alpha=1.0 - decay)
        else:
            ema[k].copy_(v)


def _plot(history: list[dict], path: Path, loss_name: str = "loss") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(ep, [h["train_loss"] for h in history], "o-", label="train loss")
    a.plot(ep, [h["val_loss"] for h in history], "s-", label="val loss")
    a.set_xlabel("epoch")
    a.set_ylabel(loss_name)
    a.legend()
    a.grid(alpha=0.3)
    b.plot(ep, [h["min_ade"] for h in history], "o-", label="minADE@64")
    b.plot(ep, [h["min_fde"] for h in history], "s-", label="minFDE@64")
    b.plot(ep, [h["cv_ade"] for h in history], "--", label="CV ADE")
    b.set_xlabel("epoch")
    b.set_ylabel("m")
    b.legend()
    b.grid(alpha=0.3)
    fig.suptitle("diffusion proposal model: training")
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=False, allow_nan=True) + "\n")
    os.replace(tmp, path)


def prepare_data(s: Settings, cache_dir: Path | None, workers: int | None, console=None) -> Dataset:
    """Load (or build and cache) the dataset, with a progress line on ``console``."""
    if console is None:
        return load_dataset(s.dataset, cache_dir, s.per_type, s.val_every, workers)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task("dataset", total=None)

        def progress(what: str, done: int, total: int) -> None:
            bar.update(task, description=what, completed=done, total=total)

        return load_dataset(s.dataset, cache_dir, s.per_type, s.val_every, workers, progress)


def train(s: Settings, out: Path, data: Dataset, console=None,
          on_epoch: Callable[[dict], None] | None = None) -> dict:
    """Train (or resume) in ``out``; returns the metrics written to ``out/metrics.json``."""
    from rich.console import Console
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    console = console or Console(stderr=True)
    t_start = time.perf_counter()
    if s.threads:
        torch.set_num_threads(s.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if len(data.train) == 0:
        raise SahError(f"dataset {data.name} has no training windows")
    schedule = NoiseSchedule(T=s.model_config.T, kind=s.schedule_kind, clip_x0=s.clip_x0)
    torch.manual_seed(s.seed)
    inner = DiffusionProposalModel(s.model_config)
    params = count_parameters(inner)
    opt = torch.optim.AdamW(inner.parameters(), lr=s.lr, weight_decay=s.weight_decay, betas=s.betas)
    steps_per_epoch = s.steps_per_epoch or math.ceil(len(data.train) / s.batch_size)
    total_steps = steps_per_epoch * s.epochs

    last = out / "last.pt"
    history: list[dict] = []
    start_epoch, best, best_epoch, global_step, prior_wall = 0, math.inf, -1, 0, 0.0
    ema: dict[str, torch.Tensor] | None = None
    if s.resume == "true" and not last.exists():
        raise SahError(f"train.resume=true but {last} does not exist")
    if last.exists() and s.resume != "false":
        payload = read_checkpoint(last, s.model_name)
        ts = payload.get("train_state")
        if ts is None:
            raise SahError(f"{last} has no training state to resume from; use another --out or train.resume=false")
        sched = payload["schedule"]
        same = (payload["model_config"] == s.plain()["model_config"] and payload["dataset"].get("name") == data.name
                and sched.get("prediction") == s.prediction and sched["kind"] == s.schedule_kind)
        if not same:
            raise SahError(f"{out} holds a run of model={payload.get('model_name')} dataset="
                           f"{payload['dataset'].get('name')}; use another --out or train.resume=false")
        norm = Normalization.from_dict(payload["normalization"])
        inner.load_state_dict(ts["model"])
        opt.load_state_dict(ts["optimizer"])
        ema = ts.get("ema") if s.ema is not None else None
        history = list(ts["history"])
        start_epoch, global_step = int(ts["epochs_done"]), int(ts["global_step"])
        best, best_epoch, prior_wall = float(ts["best_min_ade"]), int(ts["best_epoch"]), float(ts["wall_s"])
        console.print(f"resuming {out} from epoch {start_epoch}")
    else:
        norm = fit_normalization(data.train)
    if s.ema is not None and ema is None:
        ema = {k: v.detach().clone() for k, v in inner.state_dict().items()}
    model = NormalizedDenoiser(inner, norm, s.prediction, schedule.alpha_bars)
    eval_model = (NormalizedDenoiser(DiffusionProposalModel(s.model_config), norm, s.prediction, schedule.alpha_bars)
                  if s.ema is not None else model)
    val_eval = data.val.subset(eval_indices(len(data.val), s.val_windows))
    val_loss_set = data.val.subset(eval_indices(len(data.val), s.val_loss_windows))
    info = {**data.info(), "val_eval_windows": len(val_eval)}

    def save(path: Path, epoch_done: int, metrics: dict) -> None:
        weights = ema if ema is not None else inner.state_dict()
        ts = {"model": inner.state_dict(), "optimizer": opt.state_dict(), "ema": ema, "history": history,
              "epochs_done": epoch_done, "global_step": global_step, "best_min_ade": best,
              "best_epoch": best_epoch, "wall_s": prior_wall + time.perf_counter() - t_start,
              "settings": s.plain()}
        save_checkpoint(build_payload(
            model_name=s.model_name, model_config=s.model_config, state_dict=weights, normalization=norm,
            schedule={"T": schedule.T, "kind": schedule.kind, "clip_x0": schedule.clip_x0,
                      "prediction": s.prediction},
            sampling={"steps": s.sample_steps, "eta": s.eta}, dataset=info, metrics=metrics,
            epoch=epoch_done, train_state=ts), path)

    model.train()
    with Progress(TextColumn("[bold]train[/] epoch {task.fields[epoch]}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("loss {task.fields[loss]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                  console=console, transient=False, disable=total_steps == 0) as bar:
        task = bar.add_task("train", total=total_steps, completed=start_epoch * steps_per_epoch,
                            epoch=f"{start_epoch + 1}/{s.epochs}", loss="-")
        for epoch in range(start_epoch, s.epochs):
            gen = torch.Generator().manual_seed(_epoch_seed(s.seed, epoch, 1))
            torch.manual_seed(_epoch_seed(s.seed, epoch, 2))  # dropout
            order = torch.cat([torch.randperm(len(data.train), generator=gen)
                               for _ in range(math.ceil(steps_per_epoch * s.batch_size / len(data.train)))])
            losses, running = [], None
            bar.update(task, epoch=f"{epoch + 1}/{s.epochs}")
            for k in range(steps_per_epoch):
                idx = order[k * s.batch_size:(k + 1) * s.batch_size]
                hs, fut = data.train.hist_states[idx], data.train.future[idx]
                if s.augment_p > 0:
                    hs, fut, _ = augment(hs, fut, gen, p=s.augment_p)
                feats, x0 = model_inputs(hs, fut, norm.action_scale)
                for group in opt.param_groups:
                    group["lr"] = _lr_at(s, global_step, total_steps)
                loss = diffusion_loss(model, schedule, feats, x0, gen)
                if not torch.isfinite(loss):
                    raise SahError(f"training diverged at epoch {epoch + 1} step {k + 1} (loss {float(loss)}); "
                                   "lower train.lr")
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if s.grad_clip:
                    torch.nn.utils.clip_grad_norm_(inner.parameters(), s.grad_clip)
                opt.step()
                if ema is not None:
                    _ema_update(ema, inner, s.ema)
                global_step += 1
                losses.append(loss.item())
                running = losses[-1] if running is None else 0.98 * running + 0.02 * losses[-1]
                bar.update(task, advance=1, loss=f"{running:.4f}")
            if ema is not None:
                eval_model.model.load_state_dict(ema)
            metrics = evaluate(eval_model, schedule, norm, val_eval, s.val_samples, s.sample_steps, s.eta, s.seed)
            metrics["val_loss"] = validation_loss(eval_model, schedule, norm, val_loss_set, s.seed)
            metrics["train_loss"] = sum(losses) / len(losses)
            metrics["epoch"] = epoch + 1
            metrics["global_step"] = global_step
            metrics["lr"] = _lr_at(s, global_step - 1, total_steps)
            history.append(metrics)
            improved = metrics["min_ade"] < best
            if improved:
                best, best_epoch = metrics["min_ade"], epoch + 1
            save(last, epoch + 1, metrics)
            if improved:
                save(out / "best.pt", epoch + 1, metrics)
            bar.console.print(
                f"epoch {epoch + 1}/{s.epochs}: loss {metrics['train_loss']:.4f} val_loss {metrics['val_loss']:.4f} "
                f"minADE {metrics['min_ade']:.2f} minFDE {metrics['min_fde']:.2f} cv_ADE {metrics['cv_ade']:.2f} "
                f"lateral>2m {metrics['lateral_frac_samples']:.3f} (data {metrics['lateral_frac_data']:.3f})"
                + (" *" if improved else ""))
            summary = _summary(s, params, data, info, history, best_epoch, prior_wall + time.perf_counter() - t_start)
            _write_json(out / "metrics.json", summary)
            _plot(history, out / "train_curve.png", f"{s.prediction}-MSE")
            if on_epoch:
                on_epoch(metrics)
    summary = _summary(s, params, data, info, history, best_epoch, prior_wall + time.perf_counter() - t_start)
    _write_json(out / "metrics.json", summary)
    if history:
        _plot(history, out / "train_curve.png", f"{s.prediction}-MSE")
    return summary


def _summary(s: Settings, params: int, data: Dataset, info: dict, history: list[dict], best_epoch: int,
             wall_s: float) -> dict:
    best = next((h for h in history if h["epoch"] == best_epoch), history[-1] if history else None)
    out: dict[str, Any] = {
        "parameters": params, "train_windows": len(data.train), "val_windows": len(data.val),
        "train_logs": data.train.num_logs, "val_logs": data.val.num_logs,
        "val_eval_windows": info["val_eval_windows"], "val_samples": s.val_samples,
        "sample_steps": s.sample_steps, "eta": s.eta,
    }
    keys = ("min_ade", "min_fde", "cv_ade", "lateral_frac_samples", "lateral_frac_data", "nonfinite_samples",
            "val_loss", "train_loss")
    for k in keys:
        out[k] = best[k] if best else None
    if best:
        out["ade_reduction_vs_cv"] = 1.0 - best["min_ade"] / best["cv_ade"]
        out["lateral_ratio"] = (best["lateral_frac_samples"] / best["lateral_frac_data"]
                                if best["lateral_frac_data"] else None)
        out["acceptance"] = acceptance(best)
    out.update({"best_epoch": best_epoch, "epochs_done": len(history), "global_steps": history[-1]["global_step"]
                if history else 0, "wall_time_s": round(wall_s, 1), "model": s.model_name, "dataset": info,
                "settings": s.plain(), "history": history})
    return out
