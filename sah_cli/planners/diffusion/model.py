"""Diffusion proposal model: the denoiser that maps (ego history, noisy Verlet actions, t) to epsilon.

Re-implements SAH-Drive's ``DiffusionProposalModel`` (``reference/sah_drive_facts.md`` §2.4):

* 21 tokens = 5 ego-history tokens + 16 trajectory tokens of width ``d``. Each token is "PVA"
  augmented: the sequence, its first difference (padded by repeating the last row) and its second
  difference (padded at both ends) go through their own encoders (history: MLP 7 -> d -> d;
  trajectory: Linear 3 -> d), are concatenated (3d) and fused by one ``pva_encoder`` MLP
  3d -> d -> d that is shared by history and trajectory tokens.
* A timestep embedding (sinusoid -> Linear -> ReLU -> Linear) is concatenated to every token and
  projected back with Linear(2d -> d).
* 8 post-norm self-attention layers, 8 heads, FFN width 1024 (fixed, whatever ``d``), dropout 0.1,
  1-D rotary position encoding (base 10000) over the token index, applied to q and k over the full
  width before the head split (adjacent channel pairs, so head ``h`` owns its own frequency band).
* Decoder on the last 16 tokens: Linear(d, d) -> ReLU -> Linear(d, 3).

Parameters: 44 d^2 + 16,504 d + 8,195 (143,043 / 283,523 / 581,379 for d = 8 / 16 / 32).

Deliberate differences from the reference code (recorded in ``docs/fidelity.md``):

* **Attention mask.** The reference builds a boolean "|i - j| <= 1" band and *adds* it to the
  logits, which gives global attention with a +1 logit bonus on non-neighbouring tokens. This model
  uses **plain global attention** (no mask at all): that is what the released model effectively
  computes minus the accidental bias, and it needs no extra parameters.
* **Timestep scale.** The reference feeds ``t / T`` in [0, 1) to a 10000-period sinusoid, so only
  the first 2-3 of the d/2 frequencies move. Here the sinusoid sees ``t * 1000 / T`` (the usual
  DDPM range 0..999), so every frequency band varies over the chain.
* With d = 8 the head width is 1, so a rotary pair spans two heads and the encoding acts as an
  absolute (not relative) position code there; for d >= 16 each pair lies inside one head.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

#: Number of rotary / sinusoid periods (the reference's base).
ROPE_BASE = 10_000.0
#: The sinusoid sees t on a 0..999 grid whatever T is (DDPM convention; see the module docstring).
TIME_GRID = 1000.0
#: Token rows per FFN block at inference. The [rows, ffn_dim] hidden block stays small and is reused by
#: the allocator instead of a fresh 22 MB buffer per layer (N = 256), whose page faults cost ~25 %.
FFN_CHUNK_ROWS = 512
#: Inference attention keeps the batch as the innermost (contiguous) axis, padded to a multiple of
#: this many samples, so that every elementwise op and reduction runs on full SIMD vectors for every
#: sample: a sample's numbers then do not depend on its position in the batch or on the batch size
#: (the thread slices of ``sampler.denoise_from`` rely on it; ``tests/test_diffusion_model.py``).
#: 64 floats cover the unrolled loops of AVX2 (16) and AVX-512 (32) kernels.
ATTENTION_LANES = 64


@dataclass(frozen=True, slots=True)
class ModelConfig:
    """Shape of the denoiser (defaults: the released SAH-Drive config, d = 16)."""

    feature_dim: int = 16
    num_layers: int = 8
    num_heads: int = 8
    ffn_dim: int = 1024
    dropout: float = 0.1
    history_frames: int = 5
    history_features: int = 7
    future_poses: int = 16
    T: int = 100

    def __post_init__(self) -> None:
        if self.feature_dim < 4 or self.feature_dim % 2:
            raise ValueError(f"feature_dim must be even and >= 4, got {self.feature_dim}")
        if self.num_heads < 1 or self.feature_dim % self.num_heads:
            raise ValueError(f"feature_dim {self.feature_dim} is not divisible by num_heads {self.num_heads}")
        if min(self.num_layers, self.ffn_dim, self.T) < 1:
            raise ValueError("num_layers, ffn_dim and T must be >= 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.history_frames < 3 or self.future_poses < 3:
            raise ValueError("history_frames and future_poses must be >= 3 (second differences)")


def pva(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Position, first and second difference of a sequence ``[B, L, F]`` (L >= 3), all ``[B, L, F]``.

    The first difference is padded by repeating its last row, the second difference by repeating
    its first and last rows (the reference's padding).
    """
    v = x[:, 1:] - x[:, :-1]
    a = v[:, 1:] - v[:, :-1]
    v = torch.cat([v, v[:, -1:]], dim=1)
    a = torch.cat([a[:, :1], a, a[:, -1:]], dim=1)
    return x, v, a


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding ``[B, dim]`` of (already scaled) timesteps ``[B]``: [sin(t f_k), cos(t f_k)].

    Frequencies f_k = 10000^(-k / (dim/2 - 1)), k = 0 .. dim/2 - 1 (Vaswani et al. 2017, sec. 3.5).
    """
    half = dim // 2
    freqs = torch.exp(-math.log(ROPE_BASE) * torch.arange(half, dtype=torch.float32, device=t.device)
                      / max(half - 1, 1))
    # Shape: (B, half)
    angles = t.float()[:, None] * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class RotaryEncoding(nn.Module):
    """1-D rotary position encoding (Su et al. 2021) over token indices, on adjacent channel pairs."""

    def __init__(self, dim: int, max_len: int) -> None:
        super().__init__()
        inv_freq = ROPE_BASE ** (-torch.arange(0, dim, 2, dtype=torch.float32) / dim)
        # Shape: (L, dim/2)
        angles = torch.arange(max_len, dtype=torch.float32)[:, None] * inv_freq[None]
        self.register_buffer("cos", angles.cos(), persistent=False)
        self.register_buffer("sin", angles.sin(), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Rotate ``x`` ``[B, L, dim]``: each pair (x_2i, x_2i+1) at position p turns by p * theta_i."""
        length = x.shape[1]
        cos, sin = self.cos[:length], self.sin[:length]
        x1, x2 = x[..., 0::2], x[..., 1::2]
        out = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
        return out.flatten(-2)


class SelfAttentionLayer(nn.Module):
    """Post-norm transformer layer: x = LN(x + Drop(SA(x))); x = LN(x + FFN(x)), global attention."""

    def __init__(self, dim: int, heads: int, ffn_dim: int, dropout: float, rope: RotaryEncoding) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.rope = rope
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            # In-place ReLU: one fewer [B, L, ffn_dim] buffer, which dominates CPU time at d = 16.
            nn.Linear(dim, ffn_dim), nn.ReLU(inplace=True), nn.Dropout(dropout), nn.Linear(ffn_dim, dim),
            nn.Dropout(dropout),
        )
        self.norm2 = nn.LayerNorm(dim)

    def attend(self, x: torch.Tensor) -> torch.Tensor:
        """Multi-head self-attention of ``x`` ``[B, L, d]`` with RoPE on q and k; no mask.

        In eval mode without autograd: :meth:`attend_lanes` (same maths, batch-innermost layout).
        """
        if not (self.training or torch.is_grad_enabled()):
            return self.attend_lanes(x)
        return self.attend_batched(x)

    def attend_batched(self, x: torch.Tensor) -> torch.Tensor:
        """The attention as written in the paper's terms: per sample and head, softmax(q k^T / sqrt(d_h)) v."""
        b, length, d = x.shape
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        q, k = self.rope(q), self.rope(k)
        # Shape: (B, heads, L, d / heads)
        q, k, v = (z.view(b, length, self.heads, d // self.heads).transpose(1, 2) for z in (q, k, v))
        # softmax(q k^T / sqrt(d_head)) v, written out: faster than SDPA's kernel for head width 2.
        weights = torch.softmax((q * (q.shape[-1] ** -0.5)) @ k.transpose(-1, -2), dim=-1)
        y = F.dropout(weights, self.dropout, self.training) @ v
        return self.out(y.transpose(1, 2).reshape(b, length, d))

    def attend_lanes(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`attend_batched` computed with the batch as the innermost axis (inference only).

        With head width 2 (d = 16) the batched products are 2 x 21 by 21 x 2 matrices, and the
        softmax runs over rows of 21: per-op overhead and partial vectors, not arithmetic, set the
        time. Here q, k, v are laid out ``[channel, token, batch]`` (the batch padded with zeros to
        ATTENTION_LANES), the scores ``[head, query, key, batch]`` are sums of d_h broadcast products,
        and the softmax normalisation is applied after the weighted sum of v (one division per
        output instead of per score). Equal to :meth:`attend_batched` up to float rounding (checked
        in the tests); per layer at B = 128 on one core 1.7-2.1x faster than
        :meth:`attend_batched` (two interleaved timings of 2026-12-23).
        """
        b, length, d = x.shape
        heads = self.heads
        dh = d // heads
        lanes = -(-b // ATTENTION_LANES) * ATTENTION_LANES
        # Shape: (3d, L, lanes), the padding lanes zero (their scores are 0: finite, then discarded).
        qkv = x.new_zeros((3 * d, length, lanes))
        qkv[:, :, :b] = self.qkv(x).permute(2, 1, 0)
        cos = self.rope.cos[:length].t()[:, :, None]
        sin = self.rope.sin[:length].t()[:, :, None]

        def rotate(z: torch.Tensor, scale: float) -> torch.Tensor:
            # Channel pairs (2i, 2i+1) at token p turn by p theta_i; out[i, c] is channel 2i + c.
            z1, z2 = z[0::2], z[1::2]
            c, s = (cos, sin) if scale == 1.0 else (cos * scale, sin * scale)
            out = torch.empty((d // 2, 2, length, lanes), dtype=z.dtype)
            torch.mul(z1, c, out=out[:, 0]).addcmul_(z2, s, value=-1.0)
            torch.mul(z1, s, out=out[:, 1]).addcmul_(z2, c)
            return out.view(heads, dh, length, lanes)

        q = rotate(qkv[:d], dh ** -0.5)
        k = rotate(qkv[d:2 * d], 1.0)
        v = qkv[2 * d:].view(heads, dh, length, lanes)
        # Shape: (heads, L query, L key, lanes)
        scores = q[:, 0, :, None] * k[:, 0, None]
        for c in range(1, dh):
            scores.addcmul_(q[:, c, :, None], k[:, c, None])
        weights = scores.sub_(scores.amax(dim=2, keepdim=True)).exp_()  # unnormalised softmax
        # Shape: (heads, d_h, L, lanes)
        y = torch.empty((heads, dh, length, lanes), dtype=x.dtype)
        for c in range(dh):
            torch.sum(weights * v[:, c, None], dim=2, out=y[:, c])
        y.div_(weights.sum(dim=2)[:, None])
        return self.out(y.view(d, length, lanes)[:, :, :b].permute(2, 1, 0))

    def feed_forward(self, x: torch.Tensor) -> torch.Tensor:
        """``self.ffn(x)``; in eval mode without autograd, computed in blocks of FFN_CHUNK_ROWS tokens."""
        if self.training or torch.is_grad_enabled():
            return self.ffn(x)
        lin1, lin2 = self.ffn[0], self.ffn[3]  # the dropouts are identities in eval mode
        flat = x.reshape(-1, x.shape[-1])
        out = torch.empty_like(flat)
        block = torch.empty((min(FFN_CHUNK_ROWS, flat.shape[0]), lin1.out_features), dtype=flat.dtype)
        for i in range(0, flat.shape[0], FFN_CHUNK_ROWS):
            rows = flat[i:i + FFN_CHUNK_ROWS]
            hidden = torch.addmm(lin1.bias, rows, lin1.weight.t(), out=block[:len(rows)]).relu_()
            torch.addmm(lin2.bias, hidden, lin2.weight.t(), out=out[i:i + FFN_CHUNK_ROWS])
        return out.view_as(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm1(x + self.drop(self.attend(x)))
        return self.norm2(x + self.feed_forward(x))


def _mlp(d_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d), nn.ReLU(), nn.Linear(d, d))


class DiffusionProposalModel(nn.Module):
    """Epsilon-predicting denoiser over Verlet actions, conditioned on the ego history only.

    ``forward(history [B, 5, 7], sample [B, 16, 3], t [B] int in [0, T)) -> eps [B, 16, 3]``.
    The history is raw (x, y, heading, vx, vy, ax, ay in the current ego frame, SI units); the
    sample is in standardised Verlet-action space (``sampler.to_actions``).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.feature_dim
        self.hist_pos = _mlp(cfg.history_features, d)
        self.hist_vel = _mlp(cfg.history_features, d)
        self.hist_acc = _mlp(cfg.history_features, d)
        self.traj_pos = nn.Linear(3, d)
        self.traj_vel = nn.Linear(3, d)
        self.traj_acc = nn.Linear(3, d)
        self.pva_encoder = _mlp(3 * d, d)
        self.time_mlp = _mlp(d, d)
        self.time_proj = nn.Linear(2 * d, d)
        rope = RotaryEncoding(d, cfg.history_frames + cfg.future_poses)
        self.layers = nn.ModuleList(SelfAttentionLayer(d, cfg.num_heads, cfg.ffn_dim, cfg.dropout, rope)
                                    for _ in range(cfg.num_layers))
        self.decoder = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 3))
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, mean=0.0, std=0.02)
            nn.init.zeros_(m.bias)
        elif isinstance(m, nn.LayerNorm):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)

    def forward(self, history: torch.Tensor, sample: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Predict the noise in ``sample``.

        Args:
            history: ``[B, 5, 7]`` ego history (oldest first, current last) in the current ego frame.
            sample: ``[B, 16, 3]`` noisy standardised Verlet actions.
            t: ``[B]`` integer timesteps in [0, T).
        Returns:
            ``[B, 16, 3]`` predicted epsilon.
        """
        h, hv, ha = pva(history)
        hist_tok = self.pva_encoder(torch.cat([self.hist_pos(h), self.hist_vel(hv), self.hist_acc(ha)], -1))
        x, xv, xa = pva(sample)
        traj_tok = self.pva_encoder(torch.cat([self.traj_pos(x), self.traj_vel(xv), self.traj_acc(xa)], -1))
        # Shape: (B, 21, d)
        tokens = torch.cat([hist_tok, traj_tok], dim=1)
        temb = self.time_mlp(timestep_embedding(t * (TIME_GRID / self.cfg.T), self.cfg.feature_dim))
        tokens = self.time_proj(torch.cat([tokens, temb[:, None].expand_as(tokens)], dim=-1))
        for layer in self.layers:
            tokens = layer(tokens)
        return self.decoder(tokens[:, -self.cfg.future_poses:])


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
