"""Checkpoints of the diffusion proposal model: the file format, saving, and loading for planners.

A checkpoint is a ``torch.save`` dict (tensors, numbers, strings only: loadable with
``weights_only=True``):

* ``format`` / ``format_version``: :data:`CHECKPOINT_FORMAT` / :data:`CHECKPOINT_VERSION`;
* ``model_name`` (``d16``), ``model_config`` (the :class:`ModelConfig` fields), ``state_dict``
  (the denoiser weights used for sampling: the EMA weights when training kept an EMA);
* ``normalization`` (:class:`features.Normalization` as lists), ``schedule`` (T, kind, clip_x0, and
  ``prediction``: what the network regresses, ``v`` or ``epsilon``),
  ``sampling`` (default steps, eta);
* ``dataset`` (name, pools, dataset and generator versions, window counts), ``metrics``, ``epoch``;
* ``train_state`` (only in a run folder's ``last.pt`` / ``best.pt``): raw weights, optimizer,
  EMA, RNG and the per-epoch history, for resuming. :func:`export_checkpoint` drops it.

Planners call :func:`load_checkpoint` and :func:`propose`; every problem with the file (missing,
truncated, not a checkpoint, another model) is a one-line :class:`SahError` that names the
``sah train`` command producing a fitting one.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sah_cli.planners.diffusion.features import NormalizedDenoiser, Normalization, history_features, prev2_poses
from sah_cli.planners.diffusion.model import DiffusionProposalModel, ModelConfig
from sah_cli.planners.diffusion.sampler import DEFAULT_STEPS, sample_proposals
from sah_cli.planners.diffusion.schedule import NoiseSchedule
from sah_cli.types import SahError

CHECKPOINT_FORMAT = "sah-diffusion-proposal-model"
CHECKPOINT_VERSION = 1
#: Folder of the checkpoints shipped in the package; ``builtin:NAME`` in ``model.checkpoint`` means a file here.
BUILTIN_DIR = Path(__file__).resolve().parent / "checkpoints"
BUILTIN_PREFIX = "builtin:"
#: Fields compared when a caller says which model it expects.
_COMPARED = ("feature_dim", "num_layers", "num_heads", "ffn_dim", "T", "history_frames", "history_features",
             "future_poses")


def train_command(model_name: str = "d16", dataset: str = "mini") -> str:
    """The command that trains a checkpoint for ``model_name`` (quoted in error messages)."""
    out = f"outputs/train/{model_name}_{dataset}"
    return f"`sah train model={model_name} dataset={dataset} --out {out}` and pass model.checkpoint={out}/best.pt"


def resolve_checkpoint(value: str | os.PathLike | None, model_name: str = "d16") -> Path:
    """The file a ``model.checkpoint`` config value names (``builtin:NAME`` -> the packaged file).

    Raises:
        SahError: no checkpoint configured.
    """
    if value is None or str(value).strip() in ("", "null", "None"):
        raise SahError(f"no diffusion checkpoint configured for model={model_name}; train one with "
                       f"{train_command(model_name)}")
    text = str(value)
    if text.startswith(BUILTIN_PREFIX):
        return BUILTIN_DIR / text[len(BUILTIN_PREFIX):]
    return Path(text).expanduser()


def checkpoint_file_digest(value: str | os.PathLike | None, model_name: str = "d16") -> str | None:
    """The first 16 hex digits of the SHA-256 of the file a ``model.checkpoint`` value names, or
    None when none is configured or the file does not exist (the planner's own check reports that).

    Part of a simulation row's resume key: a row simulated with a checkpoint that has since been
    retrained in place (the same path, e.g. the shipped ``builtin:d16_mini.pt``) is not reused.
    """
    import hashlib

    try:
        path = resolve_checkpoint(value, model_name)
    except SahError:
        return None
    if not path.is_file():
        return None
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def weights_key(planner: Mapping[str, Any]) -> dict[str, str | None]:
    """``{"checkpoint_sha256": ...}`` for a planner config with a ``model.checkpoint``, else ``{}``:
    what a resume key adds so that rows of other weights at the same path are not reused."""
    model = planner.get("model")
    if not isinstance(model, Mapping) or model.get("checkpoint") is None:
        return {}
    return {"checkpoint_sha256": checkpoint_file_digest(model["checkpoint"], str(model.get("name", "d16")))}


@dataclass(frozen=True)
class CheckpointMeta:
    """What a planner needs besides the weights (see the module docstring for the fields)."""

    path: Path
    model_name: str
    model_config: ModelConfig
    normalization: Normalization
    schedule: NoiseSchedule
    prediction: str
    sample_steps: int
    eta: float
    dataset: dict = field(default_factory=dict)
    metrics: dict = field(default_factory=dict)
    epoch: int = 0

    @property
    def action_scale(self) -> torch.Tensor:
        """``[3]`` float64 divisor of the Verlet second differences (``scale`` of the sampler)."""
        return self.normalization.action_scale


def build_payload(*, model_name: str, model_config: ModelConfig, state_dict: Mapping[str, torch.Tensor],
                  normalization: Normalization, schedule: Mapping[str, Any], sampling: Mapping[str, Any],
                  dataset: Mapping[str, Any], metrics: Mapping[str, Any], epoch: int,
                  train_state: Mapping[str, Any] | None = None) -> dict:
    """The checkpoint dict (see the module docstring)."""
    payload = {
        "format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION,
        "model_name": str(model_name), "model_config": dataclasses.asdict(model_config),
        "state_dict": {k: v.detach().clone().cpu() for k, v in state_dict.items()},
        "normalization": normalization.to_dict(),
        "schedule": {"T": int(schedule["T"]), "kind": str(schedule["kind"]),
                     "clip_x0": None if schedule.get("clip_x0") is None else float(schedule["clip_x0"]),
                     "prediction": str(schedule.get("prediction", "epsilon"))},
        "sampling": {"steps": int(sampling["steps"]), "eta": float(sampling["eta"])},
        "dataset": dict(dataset), "metrics": dict(metrics), "epoch": int(epoch),
    }
    if train_state is not None:
        payload["train_state"] = dict(train_state)
    return payload


def save_checkpoint(payload: Mapping[str, Any], path: Path) -> None:
    """Write ``payload`` atomically (a crash never leaves a half-written checkpoint behind)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save(dict(payload), tmp)
    os.replace(tmp, path)


def export_checkpoint(src: Path, dst: Path) -> Path:
    """Copy a checkpoint without its ``train_state`` (the few-MB file a planner needs)."""
    payload = read_checkpoint(src)
    payload.pop("train_state", None)
    save_checkpoint(payload, dst)
    return Path(dst)


def _brief(exc: BaseException, limit: int = 120) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def read_checkpoint(path: Path, model_name: str = "d16") -> dict:
    """The raw checkpoint dict, format-checked; every failure is a one-line SahError."""
    path = Path(path)
    how = f"train one with {train_command(model_name)}"
    if not path.exists():
        raise SahError(f"diffusion checkpoint {path} not found; {how}")
    if path.is_dir():
        raise SahError(f"diffusion checkpoint {path} is a folder, not a file; {how}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - truncated zip, pickle garbage, wrong file type, ...
        raise SahError(f"diffusion checkpoint {path} is truncated or corrupt ({_brief(exc)}); {how}") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise SahError(f"{path} is not a sah diffusion checkpoint; {how}")
    if payload.get("format_version") != CHECKPOINT_VERSION:
        raise SahError(f"diffusion checkpoint {path} has format version {payload.get('format_version')}, "
                       f"this sah reads {CHECKPOINT_VERSION}; {how}")
    return payload


def _expected_fields(expect: ModelConfig | Mapping[str, Any] | None) -> dict:
    if expect is None:
        return {}
    items = dataclasses.asdict(expect) if isinstance(expect, ModelConfig) else dict(expect)
    return {k: items[k] for k in _COMPARED if items.get(k) is not None}


def load_checkpoint(path: str | os.PathLike | None, expect: ModelConfig | Mapping[str, Any] | None = None,
                    model_name: str | None = None, device: str | torch.device = "cpu"
                    ) -> tuple[NormalizedDenoiser, CheckpointMeta]:
    """Load a checkpoint for sampling.

    Args:
        path: the file, or a ``model.checkpoint`` value (``builtin:d16_mini.pt``, None).
        expect: the model the caller is configured for (a :class:`ModelConfig` or a mapping such
            as the ``model`` config group); a checkpoint of another shape is an error.
        model_name: the caller's model name for the messages (default: from ``expect`` or d16).
    Returns:
        (model in eval mode, taking raw history features; :class:`CheckpointMeta`).
    Raises:
        SahError: one line naming the file and the ``sah train`` command to make a fitting one.
    """
    want = _expected_fields(expect)
    name = model_name or (expect.get("name") if isinstance(expect, Mapping) else None) \
        or (f"d{want['feature_dim']}" if "feature_dim" in want else "d16")
    file = resolve_checkpoint(path, name)
    payload = read_checkpoint(file, name)
    how = f"train one with {train_command(name)}"
    try:
        cfg = ModelConfig(**payload["model_config"])
        norm = Normalization.from_dict(payload["normalization"])
        sched = payload["schedule"]
        schedule = NoiseSchedule(T=int(sched["T"]), kind=sched["kind"], clip_x0=sched["clip_x0"])
        prediction = str(sched.get("prediction", "epsilon"))
        sampling = payload["sampling"]
        state = payload["state_dict"]
    except (KeyError, TypeError, ValueError) as exc:
        raise SahError(f"diffusion checkpoint {file} is incomplete or corrupt ({_brief(exc)}); {how}") from None
    got = dataclasses.asdict(cfg)
    diff = [f"{k} {got[k]} (expected {v})" for k, v in want.items() if got.get(k) != v]
    if diff:
        raise SahError(f"diffusion checkpoint {file} is a {payload.get('model_name', '?')} model that does not "
                       f"match model={name}: {', '.join(diff)}; {how}")
    if schedule.T != cfg.T:
        raise SahError(f"diffusion checkpoint {file}: schedule T {schedule.T} differs from model T {cfg.T}; {how}")
    model = DiffusionProposalModel(cfg)
    try:
        model.load_state_dict(state, strict=True)
    except (RuntimeError, KeyError, TypeError) as exc:
        raise SahError(f"diffusion checkpoint {file} does not fit its model config ({_brief(exc)}); {how}") from None
    if not all(torch.isfinite(p).all() for p in model.parameters()):
        raise SahError(f"diffusion checkpoint {file} has non-finite weights; {how}")
    try:
        wrapped = NormalizedDenoiser(model, norm, prediction, schedule.alpha_bars).to(device).eval()
    except ValueError as exc:
        raise SahError(f"diffusion checkpoint {file}: {exc}; {how}") from None
    meta = CheckpointMeta(path=file, model_name=str(payload.get("model_name", name)), model_config=cfg,
                          normalization=norm, schedule=schedule, prediction=prediction,
                          sample_steps=int(sampling.get("steps", DEFAULT_STEPS)), eta=float(sampling.get("eta", 0.0)),
                          dataset=dict(payload.get("dataset", {})), metrics=dict(payload.get("metrics", {})),
                          epoch=int(payload.get("epoch", 0)))
    return wrapped, meta


def propose(model: NormalizedDenoiser, meta: CheckpointMeta, ego_history: np.ndarray | torch.Tensor,
            num_samples: int, steps: int | None = None, eta: float | None = None,
            generator: torch.Generator | None = None) -> torch.Tensor:
    """Sample proposals for a planner: ``[N, 16, 3]`` float64 poses at 0.5 .. 8 s in the current ego frame.

    Args:
        ego_history: ``[H, 11]`` ego states (world frame, last row = now; H = 21 in the simulator).
        steps, eta: DDIM settings (default: the checkpoint's).
    Drop non-finite samples with ``sampler.finite_mask``; convert with ``sampler.local_to_global``.
    """
    hist = ego_history if isinstance(ego_history, torch.Tensor) else torch.from_numpy(np.array(ego_history, np.float64))
    feats = history_features(hist.double())
    return sample_proposals(model, meta.schedule, feats.float(), prev2_poses(feats), num_samples,
                            steps=meta.sample_steps if steps is None else int(steps),
                            eta=meta.eta if eta is None else float(eta), generator=generator,
                            scale=meta.action_scale)
