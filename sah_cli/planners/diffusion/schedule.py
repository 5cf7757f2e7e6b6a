"""Noise schedule maths for the diffusion proposal model: forward noising, x0 estimate, DDIM steps.

Pure maths, no network and no sampling loop (diffusers' scheduler/model/sampler split). Notation
follows DDPM (Ho et al. 2020) and DDIM (Song et al. 2021, arXiv 2010.02502): beta_t, alpha_t =
1 - beta_t, alpha_bar_t = prod_{s<=t} alpha_s, t in [0, T).

Default: the cosine schedule (Nichol & Dhariwal 2021, eq. 17), whose alpha_bar at t = T - 1 is
about 2.4e-7 for T = 100, so training reaches (practically) pure noise and matches sampling from
N(0, I). The reference uses ``scaled_linear`` (alpha_bar_99 = 0.4846, never pure noise); it stays
available as an option but is not the default (``docs/fidelity.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, NamedTuple, get_args

import torch

ScheduleKind = Literal["cosine", "scaled_linear", "linear"]
Spacing = Literal["trailing", "linspace", "leading"]
#: Offset s of the cosine schedule and its beta cap (Nichol & Dhariwal 2021, sec. 3.2).
COSINE_S = 0.008
COSINE_MAX_BETA = 0.999


def make_betas(kind: ScheduleKind, T: int, beta_start: float, beta_end: float) -> torch.Tensor:
    """Betas ``[T]`` (float64) of a named schedule; ValueError naming the options if unknown."""
    if kind == "cosine":
        # alpha_bar(u) = cos^2((u + s) / (1 + s) * pi / 2);  beta_i = 1 - alpha_bar((i+1)/T) / alpha_bar(i/T)
        u = torch.arange(T + 1, dtype=torch.float64) / T
        ab = torch.cos((u + COSINE_S) / (1.0 + COSINE_S) * math.pi / 2.0) ** 2
        return (1.0 - ab[1:] / ab[:-1]).clamp(max=COSINE_MAX_BETA)
    if kind == "scaled_linear":
        return torch.linspace(beta_start**0.5, beta_end**0.5, T, dtype=torch.float64) ** 2
    if kind == "linear":
        return torch.linspace(beta_start, beta_end, T, dtype=torch.float64)
    raise ValueError(f"unknown schedule kind {kind!r}; valid options: {', '.join(get_args(ScheduleKind))}")


class DDIMStep(NamedTuple):
    """Result of one DDIM step: the sample at ``t_prev`` and the (clipped) x0 estimate, both ``[B, ...]``."""

    prev_sample: torch.Tensor
    pred_x0: torch.Tensor


@dataclass(frozen=True, slots=True)
class NoiseSchedule:
    """A discrete variance-preserving noise schedule with T steps and its DDIM update.

    Args:
        T: number of training timesteps.
        kind: ``"cosine"`` (default), ``"scaled_linear"`` (the reference) or ``"linear"``.
        beta_start, beta_end: beta range of the linear kinds (ignored by ``"cosine"``).
        clip_x0: clip the predicted x0 to [-clip_x0, clip_x0] inside ``ddim_step`` (the reference
            clips to +-1, i.e. +-4 m per step^2 in Verlet units); None disables clipping.
    """

    T: int = 100
    kind: ScheduleKind = "cosine"
    beta_start: float = 1e-4
    beta_end: float = 0.02
    clip_x0: float | None = 1.0
    betas: torch.Tensor = field(init=False, repr=False, compare=False)
    alphas: torch.Tensor = field(init=False, repr=False, compare=False)
    alpha_bars: torch.Tensor = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.T < 1:
            raise ValueError(f"T must be >= 1, got {self.T}")
        if self.clip_x0 is not None and self.clip_x0 <= 0:
            raise ValueError(f"clip_x0 must be positive or None, got {self.clip_x0}")
        betas = make_betas(self.kind, self.T, self.beta_start, self.beta_end)
        alphas = 1.0 - betas
        object.__setattr__(self, "betas", betas)
        object.__setattr__(self, "alphas", alphas)
        object.__setattr__(self, "alpha_bars", torch.cumprod(alphas, dim=0))

    def __len__(self) -> int:
        return self.T

    def alpha_bar(self, t: int | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """alpha_bar_t broadcastable against ``like`` ``[B, ...]``; t < 0 means alpha_bar = 1 (clean).

        ``t`` is an int or an integer tensor ``[B]``; the result has ``like``'s dtype and device.
        """
        if isinstance(t, int):
            value = self.alpha_bars[t] if t >= 0 else torch.ones((), dtype=torch.float64)
            return value.to(like)
        t = t.long().cpu()
        value = torch.where(t >= 0, self.alpha_bars[t.clamp(min=0)], torch.ones((), dtype=torch.float64))
        return value.reshape(-1, *([1] * (like.ndim - 1))).to(like)

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, t: int | torch.Tensor) -> torch.Tensor:
        """Forward process q(x_t | x_0): x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) eps (DDIM eq. 4)."""
        ab = self.alpha_bar(t, x0)
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * eps

    def predict_x0(self, xt: torch.Tensor, eps: torch.Tensor, t: int | torch.Tensor,
                   clip: float | None = None) -> torch.Tensor:
        """x0 estimate from x_t and epsilon (DDIM eq. 9), optionally clipped to [-clip, clip]."""
        ab = self.alpha_bar(t, xt)
        x0 = (xt - (1.0 - ab).sqrt() * eps) / ab.sqrt()
        return x0 if clip is None else x0.clamp(-clip, clip)

    def ddim_step(self, xt: torch.Tensor, eps_pred: torch.Tensor, t: int | torch.Tensor,
                  t_prev: int | torch.Tensor, eta: float = 0.0,
                  generator: torch.Generator | None = None) -> DDIMStep:
        """One DDIM update x_t -> x_{t_prev} (t_prev < t; t_prev = -1 lands on the clean sample).

        eta = 0 is deterministic DDIM, eta = 1 the DDPM posterior variance. Noise is drawn from
        ``generator`` only when eta > 0.
        """
        if eta < 0:
            raise ValueError(f"eta must be >= 0, got {eta}")
        # 1. alpha_bar at t and at t_prev (alpha_bar_{-1} = 1, diffusers' set_alpha_to_one).
        ab_t = self.alpha_bar(t, xt)
        ab_prev = self.alpha_bar(t_prev, xt)
        # 2. predicted x0, DDIM eq. (12) first term "predicted x_0" (= eq. 9 solved for x0), clipped.
        x0 = self.predict_x0(xt, eps_pred, t, clip=self.clip_x0)
        # 3. sigma_t(eta) = eta * sqrt((1 - ab_prev) / (1 - ab_t)) * sqrt(1 - ab_t / ab_prev), eq. (16).
        sigma = eta * ((1.0 - ab_prev) / (1.0 - ab_t)).sqrt() * (1.0 - ab_t / ab_prev).sqrt()
        # 4. "direction pointing to x_t", eq. (12) second term: sqrt(1 - ab_prev - sigma^2) * eps.
        direction = (1.0 - ab_prev - sigma**2).clamp(min=0.0).sqrt() * eps_pred
        # 5. x_{t_prev} = sqrt(ab_prev) * x0 + direction + sigma * z, eq. (12).
        prev = ab_prev.sqrt() * x0 + direction
        if eta > 0:
            z = torch.randn(xt.shape, generator=generator, dtype=xt.dtype,
                            device=generator.device if generator is not None else xt.device)
            prev = prev + sigma * z.to(xt.device)
        return DDIMStep(prev, x0)

    def timesteps(self, num_steps: int, spacing: Spacing = "trailing") -> list[int]:
        """Descending timesteps for few-step sampling, e.g. T = 100, 10 steps -> 99, 89, ..., 9.

        ``"trailing"`` (default) always starts at T - 1 (pure noise) and ends at T / n - 1;
        ``"linspace"`` spans T - 1 .. 0; ``"leading"`` is diffusers' default (90, 80, ..., 0 for 10
        steps, which never starts at T - 1). Step k goes from ``ts[k]`` to ``ts[k + 1]`` (-1 after
        the last), taken from this list rather than from t - T // n (diffusers issue 12633).
        """
        if not 1 <= num_steps <= self.T:
            raise ValueError(f"num_steps must be in [1, {self.T}], got {num_steps}")
        if spacing == "trailing":
            ts = [round(self.T - k * self.T / num_steps) - 1 for k in range(num_steps)]
        elif spacing == "linspace":
            ts = [round((self.T - 1) * (1 - k / max(num_steps - 1, 1))) for k in range(num_steps)]
        elif spacing == "leading":
            ts = [(num_steps - 1 - k) * (self.T // num_steps) for k in range(num_steps)]
        else:
            raise ValueError(f"unknown spacing {spacing!r}; valid options: {', '.join(get_args(Spacing))}")
        return ts
