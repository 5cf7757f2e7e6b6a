"""Model inputs shared by training and planning: the ego-history features, prev2, normalisation.

One definition of what the denoiser sees, used by :mod:`dataset` (training windows cut from logs)
and by the planners (a live ``[21, 11]`` ego history, last row = now), so the two can not drift.

History: :data:`HISTORY_FRAMES` = 5 frames :data:`HISTORY_SPACING_S` = 0.5 s apart, i.e. the
states at -2.0, -1.5, -1.0, -0.5 and 0 s (rows -21, -16, -11, -6, -1 of a 0.1 s log). The spacing
equals the future spacing (``sampler.FUTURE_DT_S``), so the last two frames are exactly the Verlet
anchor ``prev2`` (poses at -0.5 s and 0 s); the reference mixes 0.35/0.4 s history steps with 0.5 s
future steps (``docs/fidelity.md``).

Features per frame (7, SI units, in the *current* ego frame, rear axle): x, y, heading (wrapped),
vx, vy, ax, ay. The velocity and acceleration are the frame's body-frame vectors (``StateIdx``)
rotated into the current ego frame by the frame's relative heading, so a frame that was heading
elsewhere reports where it was moving in today's frame.

Normalisation (:class:`Normalization`, fitted on the training windows and stored in every
checkpoint): the history is standardised per (frame, feature) inside :class:`NormalizedDenoiser`
(planners pass raw features), and the Verlet actions are divided by their per-channel standard
deviation (``action_scale``, passed as ``scale`` to ``sampler.to_actions`` / ``from_actions``)
instead of the reference's constant 4, so that the diffused variable has unit variance as the
cosine schedule (pure noise at T) assumes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from sah_cli.planners.diffusion.model import DiffusionProposalModel
from sah_cli.planners.diffusion.sampler import FUTURE_DT_S
from sah_cli.types import StateIdx

#: Log / simulation step [s].
LOG_DT_S = 0.1
#: Ego-history frames the model sees (oldest first, the current state last).
HISTORY_FRAMES = 5
#: Spacing of the history frames [s]; equal to the future spacing (the Verlet anchor needs it).
HISTORY_SPACING_S = 0.5
#: The same spacing in log rows.
HISTORY_STRIDE = round(HISTORY_SPACING_S / LOG_DT_S)
#: Log rows a history spans, current row included (21: 2 s + now).
HISTORY_ROWS = (HISTORY_FRAMES - 1) * HISTORY_STRIDE + 1
#: Features per history frame: x, y, heading, vx, vy, ax, ay.
HISTORY_FEATURES = 7
#: Predicted future poses (x, y, heading) and their spacing in log rows.
FUTURE_POSES = 16
FUTURE_STRIDE = round(FUTURE_DT_S / LOG_DT_S)
#: Log rows after "now" a training window needs (8 s).
FUTURE_ROWS = FUTURE_POSES * FUTURE_STRIDE
#: Columns of a raw state row that the features use, in feature order.
STATE_COLUMNS = (StateIdx.X, StateIdx.Y, StateIdx.YAW, StateIdx.VX, StateIdx.VY, StateIdx.AX, StateIdx.AY)

assert abs(HISTORY_SPACING_S - FUTURE_DT_S) < 1e-12, "prev2 = last two history frames needs equal spacing"

TensorOrArray = torch.Tensor | npt.NDArray[np.float64]


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + torch.pi, 2.0 * torch.pi) - torch.pi


def history_rows(ego_history: TensorOrArray) -> TensorOrArray:
    """The 5 history frames ``[..., 5, S]`` of an ego log ``[..., H, S]`` (last row = now).

    Picks rows -21, -16, -11, -6, -1. A log shorter than :data:`HISTORY_ROWS` is padded at the
    front by repeating its first row (a vehicle that "was standing there"), so any H >= 1 works.
    """
    h = ego_history.shape[-2]
    if h < 1:
        raise ValueError("ego history must have at least one row")
    idx = [max(h - 1 - k * HISTORY_STRIDE, 0) for k in range(HISTORY_FRAMES - 1, -1, -1)]
    return ego_history[..., idx, :]


def frame_features(states: TensorOrArray, origin: TensorOrArray | None = None) -> TensorOrArray:
    """Features ``[..., F, 7]`` of states ``[..., F, S >= 7]`` (``StateIdx`` columns) in the frame ``origin``.

    Args:
        states: rows with x, y, yaw (world or any common frame) and body-frame vx, vy, ax, ay.
        origin: ``[..., 3]`` pose (x, y, yaw) of the frame, in the states' frame; default: the
            last row of ``states`` (the current pose).
    Returns:
        x, y, heading (wrapped to [-pi, pi)) of each row relative to ``origin``, and its
        velocity / acceleration vectors rotated by the row's relative heading; same type as
        ``states`` (numpy in -> float64 numpy out).
    """
    is_np = isinstance(states, np.ndarray)
    s = torch.from_numpy(np.array(states, dtype=np.float64)) if is_np else states  # copy: logs are read-only
    cols = list(int(c) for c in STATE_COLUMNS)
    s = s[..., cols]
    if origin is None:
        o = s[..., -1, :3]
    else:
        o = torch.from_numpy(np.array(origin, dtype=np.float64)) if isinstance(origin, np.ndarray) else origin
        o = o.to(s)
    c, sn = torch.cos(o[..., 2])[..., None], torch.sin(o[..., 2])[..., None]
    dx, dy = s[..., 0] - o[..., None, 0], s[..., 1] - o[..., None, 1]
    rel_yaw = _wrap(s[..., 2] - o[..., None, 2])
    rc, rs = torch.cos(rel_yaw), torch.sin(rel_yaw)
    out = torch.stack([
        c * dx + sn * dy, -sn * dx + c * dy, rel_yaw,
        rc * s[..., 3] - rs * s[..., 4], rs * s[..., 3] + rc * s[..., 4],
        rc * s[..., 5] - rs * s[..., 6], rs * s[..., 5] + rc * s[..., 6],
    ], dim=-1)
    return out.numpy() if is_np else out


def history_features(ego_history: TensorOrArray) -> TensorOrArray:
    """The model input ``[..., 5, 7]`` from a planner's ego history ``[..., H, 11]`` (last row = now).

    This is the planner-side path; the training windows go through the same
    :func:`frame_features` (``dataset.py``), so both give identical features for the same log.
    """
    return frame_features(history_rows(ego_history))


def prev2_poses(features: TensorOrArray) -> TensorOrArray:
    """The Verlet anchor ``[..., 2, 3]``: poses at -0.5 s and 0 s from history features ``[..., 5, 7]``."""
    return features[..., -2:, :3]


@dataclass(frozen=True)
class Normalization:
    """Normalisation fitted on the training windows.

    Attributes:
        hist_mean, hist_std: ``[5, 7]`` per (frame, feature) mean and standard deviation of the
            history features (std floored: the current frame's pose is always 0).
        action_scale: ``[3]`` per-channel standard deviation of the Verlet second differences
            (x [m], y [m], heading [rad]); the diffused variable is the second difference / scale.
    """

    hist_mean: torch.Tensor
    hist_std: torch.Tensor
    action_scale: torch.Tensor

    #: Smallest standard deviation used (constant features get std 1 instead).
    MIN_STD = 1e-6

    @staticmethod
    def fit(features: torch.Tensor, second_diff: torch.Tensor) -> Normalization:
        """Fit on history features ``[N, 5, 7]`` and unscaled Verlet second differences ``[N, 16, 3]``."""
        f = features.double()
        mean = f.mean(dim=0)
        std = f.std(dim=0, unbiased=False)
        const = std < Normalization.MIN_STD
        mean = torch.where(const, torch.zeros_like(mean), mean)
        std = torch.where(const, torch.ones_like(std), std)
        scale = second_diff.double().reshape(-1, 3).pow(2).mean(dim=0).sqrt()  # RMS about zero
        scale = torch.where(scale < Normalization.MIN_STD, torch.ones_like(scale), scale)
        return Normalization(mean.float(), std.float(), scale)

    @staticmethod
    def identity() -> Normalization:
        shape = (HISTORY_FRAMES, HISTORY_FEATURES)
        return Normalization(torch.zeros(shape), torch.ones(shape), torch.ones(3, dtype=torch.float64))

    def to_dict(self) -> dict:
        return {"hist_mean": self.hist_mean.tolist(), "hist_std": self.hist_std.tolist(),
                "action_scale": self.action_scale.tolist()}

    @staticmethod
    def from_dict(d: dict) -> Normalization:
        norm = Normalization(torch.tensor(d["hist_mean"], dtype=torch.float32),
                             torch.tensor(d["hist_std"], dtype=torch.float32),
                             torch.tensor(d["action_scale"], dtype=torch.float64))
        if norm.hist_mean.shape != (HISTORY_FRAMES, HISTORY_FEATURES) or norm.hist_std.shape != norm.hist_mean.shape \
                or norm.action_scale.shape != (3,):
            raise ValueError("normalisation has the wrong shapes")
        if not (torch.isfinite(norm.hist_mean).all() and (norm.hist_std > 0).all() and (norm.action_scale > 0).all()):
            raise ValueError("normalisation has non-finite or non-positive values")
        return norm


#: What the network regresses: "v" (v = sqrt(ab) eps - sqrt(1 - ab) x0, Salimans & Ho 2022) or "epsilon".
PREDICTIONS = ("v", "epsilon")


class NormalizedDenoiser(nn.Module):
    """The denoiser as the sampler sees it: ``forward(raw history, sample, t) -> epsilon``.

    Standardises the history with the fitted statistics, runs the network, and, for a network
    trained to predict ``v``, converts its output to epsilon: eps = sqrt(1 - ab_t) x_t + sqrt(ab_t) v.
    (With the cosine schedule ab_99 = 2.4e-7, so an epsilon network's x0 estimate at the first DDIM
    step, (x_t - sqrt(1 - ab) eps) / sqrt(ab), multiplies its error by ~2000; v is well conditioned
    at every t; ``docs/fidelity.md``.) Behaves like :class:`DiffusionProposalModel` for the sampler
    (``cfg``, ``parameters()``, ``eval()``); statistics and schedule are buffers, so the parameter
    count is the inner model's.
    """

    def __init__(self, model: DiffusionProposalModel, norm: Normalization, prediction: str = "epsilon",
                 alpha_bars: torch.Tensor | None = None) -> None:
        super().__init__()
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {', '.join(PREDICTIONS)}, got {prediction!r}")
        if prediction == "v" and (alpha_bars is None or alpha_bars.shape != (model.cfg.T,)):
            raise ValueError("v-prediction needs the schedule's alpha_bars [T]")
        self.model = model
        self.prediction = prediction
        self.register_buffer("hist_mean", norm.hist_mean.float().clone())
        self.register_buffer("hist_std", norm.hist_std.float().clone())
        ab = alpha_bars.double() if alpha_bars is not None else torch.ones(model.cfg.T, dtype=torch.float64)
        self.register_buffer("sqrt_ab", ab.sqrt().float())
        self.register_buffer("sqrt_1m_ab", (1.0 - ab).sqrt().float())

    @property
    def cfg(self):
        return self.model.cfg

    def network(self, history: torch.Tensor, sample: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The network's own output (epsilon or v) for raw history features."""
        return self.model((history - self.hist_mean) / self.hist_std, sample, t)

    def target(self, x0: torch.Tensor, eps: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The regression target of :meth:`network` for clean ``x0`` noised with ``eps`` at ``t``."""
        if self.prediction == "epsilon":
            return eps
        a, s = self.sqrt_ab[t].view(-1, 1, 1), self.sqrt_1m_ab[t].view(-1, 1, 1)
        return a * eps - s * x0

    def forward(self, history: torch.Tensor, sample: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        out = self.network(history, sample, t)
        if self.prediction == "epsilon":
            return out
        a, s = self.sqrt_ab[t].view(-1, 1, 1), self.sqrt_1m_ab[t].view(-1, 1, 1)
        return s * sample + a * out
