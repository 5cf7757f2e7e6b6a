"""Diffusion proposal sampling: Verlet standardisation, the reverse DDIM loop, local -> global poses.

Stage: learning branch of the SAH planner (``reference/sah_drive_facts.md`` §1.5, §2.3, §2.6).
The model diffuses standardised Verlet actions, a_k = (p_k - 2 p_{k-1} + p_{k-2}) / 4, of the 16
future poses (0.5 s apart) given the two poses before them.

Spacing fix (``docs/fidelity.md``): the reference prepends the last two *history* frames, which are
0.35 s (training) or 0.4 s (simulation) apart, so the constant-velocity prior of the first action is
mis-scaled and differs between training and test. Here ``prev2`` must hold the ego poses at
**-0.5 s and 0 s** in the current ego frame (the second is (0, 0, 0)), spaced like the future.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import torch

from sah_cli.geometry import to_global
from sah_cli.planners.diffusion.model import DiffusionProposalModel
from sah_cli.planners.diffusion.schedule import NoiseSchedule

#: Divisor of the Verlet actions (the reference's "magic" max_dist = 4).
VERLET_SCALE = 4.0
#: Spacing of the 16 predicted poses [s].
FUTURE_DT_S = 0.5
#: DDIM steps used when a caller does not say. Measured with bench/diffusion_bench.py (d = 16, 2 threads,
#: median of 5): N = 256 takes 236-327 ms at 5 steps and 529-656 ms at 10, so 5 is the most that keeps
#: the 400 ms budget; N = 32 takes ~48 ms at 5 steps.
DEFAULT_STEPS = 5
HEADING = 2

TensorOrArray = torch.Tensor | npt.NDArray[np.float64]


def _as_tensor(x: TensorOrArray) -> tuple[torch.Tensor, bool]:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(x), True
    return x, False


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def _steps(poses: torch.Tensor) -> torch.Tensor:
    """Differences along the time axis ``[..., L, 3] -> [..., L-1, 3]``, heading differences wrapped."""
    d = poses[..., 1:, :] - poses[..., :-1, :]
    return torch.cat([d[..., :HEADING], _wrap(d[..., HEADING:])], dim=-1)


def to_actions(future: TensorOrArray, prev2: TensorOrArray, scale: float = VERLET_SCALE) -> TensorOrArray:
    """Standardised Verlet actions a_k = (p_k - 2 p_{k-1} + p_{k-2}) / scale.

    Args:
        future: ``[B, 16, 3]`` poses (x [m], y [m], heading [rad]) at 0.5 s .. 8.0 s, ego frame.
        prev2: ``[B, 2, 3]`` (or ``[2, 3]``) poses at -0.5 s and 0 s, same frame and spacing.
        scale: divisor of the second differences.
    Returns:
        ``[B, 16, 3]`` actions, same type (tensor or array) as ``future``. Heading differences are
        wrapped to [-pi, pi), so a heading sequence that crosses +-pi gives small actions.
    """
    fut, is_np = _as_tensor(future)
    p2, _ = _as_tensor(prev2)
    p2 = p2.to(fut).expand(*fut.shape[:-2], 2, fut.shape[-1])
    v = _steps(torch.cat([p2, fut], dim=-2))
    actions = (v[..., 1:, :] - v[..., :-1, :]) / scale
    return actions.numpy() if is_np else actions


def from_actions(actions: TensorOrArray, prev2: TensorOrArray, scale: float = VERLET_SCALE) -> TensorOrArray:
    """Inverse of :func:`to_actions`: integrate p_k = 2 p_{k-1} - p_{k-2} + scale * a_k from ``prev2``.

    Args:
        actions: ``[B, 16, 3]`` standardised actions.
        prev2: ``[B, 2, 3]`` (or ``[2, 3]``) poses at -0.5 s and 0 s.
    Returns:
        ``[B, 16, 3]`` poses, same type as ``actions``. Headings are continuous (not wrapped).
    """
    act, is_np = _as_tensor(actions)
    p2, _ = _as_tensor(prev2)
    p2 = p2.to(act).expand(*act.shape[:-2], 2, act.shape[-1])
    # v_k = p_k - p_{k-1} = v_0 + scale * sum_{j<=k} a_j ;  p_k = p_0 + sum_{j<=k} v_j
    v0 = _steps(p2)
    v = v0 + scale * torch.cumsum(act, dim=-2)
    poses = p2[..., 1:, :] + torch.cumsum(v, dim=-2)
    return poses.numpy() if is_np else poses


def _batch(x: torch.Tensor, n: int, rank: int, name: str) -> torch.Tensor:
    """Give ``x`` a leading batch of ``n`` (from none, 1 or n)."""
    if x.ndim == rank - 1:
        x = x[None]
    if x.ndim != rank or x.shape[0] not in (1, n):
        raise ValueError(f"{name} must have shape [{n} or 1, ...] with {rank} dims, got {tuple(x.shape)}")
    return x.expand(n, *x.shape[1:])


def sample_actions(model: DiffusionProposalModel, schedule: NoiseSchedule, history: TensorOrArray,
                   num_samples: int, steps: int = DEFAULT_STEPS, eta: float = 0.0,
                   generator: torch.Generator | None = None) -> torch.Tensor:
    """Draw ``num_samples`` standardised Verlet-action samples ``[N, 16, 3]`` in one batch.

    DDIM from x_{T-1} ~ N(0, I) over ``schedule.timesteps(steps)`` (trailing spacing) to the clean
    sample. Runs under ``torch.no_grad`` with the model in eval mode (its previous mode is restored).

    Args:
        history: ``[5, 7]``, ``[1, 5, 7]`` or ``[N, 5, 7]`` ego history (see the model).
        steps: number of denoiser calls.
        eta: DDIM stochasticity (0 = deterministic given the initial noise).
        generator: source of all randomness (initial noise and, for eta > 0, step noise).
    """
    if num_samples < 1:
        raise ValueError(f"num_samples must be >= 1, got {num_samples}")
    device = next(model.parameters()).device
    noise_device = generator.device if generator is not None else device
    x = torch.randn((num_samples, model.cfg.future_poses, 3), generator=generator, device=noise_device).to(device)
    return denoise_from(model, schedule, history, x, schedule.timesteps(steps), eta=eta, generator=generator)


def sample_proposals(model: DiffusionProposalModel, schedule: NoiseSchedule, history: TensorOrArray,
                     prev2: TensorOrArray, num_samples: int, steps: int = DEFAULT_STEPS, eta: float = 0.0,
                     generator: torch.Generator | None = None, scale: float = VERLET_SCALE) -> torch.Tensor:
    """Sample ``num_samples`` future pose sequences ``[N, 16, 3]`` (float64, current ego frame).

    Args:
        history: ``[5, 7]`` / ``[1, 5, 7]`` / ``[N, 5, 7]`` ego history in the current ego frame.
        prev2: ``[2, 3]`` / ``[1, 2, 3]`` / ``[N, 2, 3]`` poses at -0.5 s and 0 s (module docstring).
        steps, eta, generator: see :func:`sample_actions`.
    Returns:
        Poses at 0.5 .. 8.0 s (x [m], y [m], continuous heading [rad]); may hold NaN/inf if the
        model does (filter with :func:`finite_mask`).
    """
    actions = sample_actions(model, schedule, history, num_samples, steps, eta, generator)
    p2, _ = _as_tensor(prev2)
    p2 = _batch(p2.to(device=actions.device, dtype=torch.float64), num_samples, 3, "prev2")
    return from_actions(actions.double(), p2, scale)


def local_to_global(poses_local: TensorOrArray, ego_pose: npt.ArrayLike, dt_out: float = 0.1,
                    dt_in: float = FUTURE_DT_S) -> npt.NDArray[np.float64]:
    """Prepend the current pose, resample in time and express the proposals in the world frame.

    Args:
        poses_local: ``[N, K, 3]`` poses at dt_in, 2 dt_in, ..., K dt_in in the ego frame.
        ego_pose: current ego (x [m], y [m], yaw [rad]) in the world frame.
        dt_out: output spacing [s]; must divide dt_in.
    Returns:
        ``[N, K dt_in / dt_out + 1, 3]`` world-frame poses from t = 0 (the ego pose itself),
        linear in x, y and in the unwrapped heading, heading wrapped to [-pi, pi). K = 16, dt_out =
        0.1 gives 81 poses.
    """
    if isinstance(poses_local, torch.Tensor):
        poses_local = poses_local.detach().cpu().numpy()
    p = np.asarray(poses_local, dtype=np.float64)
    ratio = dt_in / dt_out
    if dt_out <= 0 or abs(ratio - round(ratio)) > 1e-9:
        raise ValueError(f"dt_out = {dt_out} s must be positive and divide dt_in = {dt_in} s")
    n, k = p.shape[0], p.shape[1]
    # Shape: (N, K + 1, 3) with the current pose (0, 0, 0) first.
    p = np.concatenate([np.zeros((n, 1, 3)), p], axis=1)
    p[..., HEADING] = np.unwrap(p[..., HEADING], axis=1)
    r = round(ratio)
    j = np.arange(k * r + 1)
    lo = np.minimum(j // r, k - 1)
    frac = (j - lo * r)[:, None] / r
    out = p[:, lo] * (1.0 - frac) + p[:, lo + 1] * frac
    return to_global(out, np.asarray(ego_pose, dtype=np.float64))


def finite_mask(poses: TensorOrArray) -> npt.NDArray[np.bool_]:
    """``[N]`` True where every number of sample ``poses[i]`` (``[N, ...]``) is finite."""
    if isinstance(poses, torch.Tensor):
        poses = poses.detach().cpu().numpy()
    p = np.asarray(poses)
    return np.isfinite(p.reshape(p.shape[0], -1)).all(axis=1)


#: Smallest batch slice worth a thread of its own in :func:`denoise_from` (below it the model's
#: per-op overhead, not its arithmetic, sets the time).
MIN_PARALLEL_SLICE = 32


def parallel_slices(n: int, eta: float, device: torch.device) -> int:
    """How many threads :func:`denoise_from` splits a batch of ``n`` samples over.

    One per torch intra-op thread (``torch.get_num_threads()``), at least MIN_PARALLEL_SLICE samples
    each; 1 (the plain loop) on a GPU, for eta > 0 (the step noise is drawn for the whole batch in
    order) and in a single-threaded process (a simulation worker).
    """
    if device.type != "cpu" or eta > 0:
        return 1
    return max(1, min(torch.get_num_threads(), n // MIN_PARALLEL_SLICE))


def _ddim_loop(model: DiffusionProposalModel, schedule: NoiseSchedule, hist: torch.Tensor, x: torch.Tensor,
               timesteps: list[int], eta: float, generator: torch.Generator | None) -> torch.Tensor:
    """The DDIM steps on one batch (model already in eval mode); no gradients in this thread."""
    n, device = x.shape[0], x.device
    with torch.no_grad():
        for i, t in enumerate(timesteps):
            t_prev = timesteps[i + 1] if i + 1 < len(timesteps) else -1
            eps = model(hist, x, torch.full((n,), t, dtype=torch.long, device=device))
            x = schedule.ddim_step(x, eps, t, t_prev, eta=eta, generator=generator).prev_sample
    return x


def _ddim_parallel(model: DiffusionProposalModel, schedule: NoiseSchedule, hist: torch.Tensor, x: torch.Tensor,
                   timesteps: list[int], slices: int) -> torch.Tensor:
    """:func:`_ddim_loop` (eta = 0) on ``slices`` contiguous slices of the batch, one Python thread
    each with one intra-op thread, concatenated in order.

    Every sample is denoised independently of the others (per-sample attention, per-row matrix
    products and norms), so this gives the same numbers as one batch (``tests/test_diffusion_model.py``
    checks it bit for bit). It exists because torch's own parallelism, splitting each of the ~50
    small ops per layer over 2 threads, gained only 1.25x on 2 cores and collapsed when another
    process took a core (its threads spin-wait for each other); whole slices in parallel do not.
    """
    from concurrent.futures import ThreadPoolExecutor

    def run() -> torch.Tensor:
        with ThreadPoolExecutor(max_workers=slices, thread_name_prefix="sah-ddim") as pool:
            futures = [pool.submit(_ddim_loop, model, schedule, h, xs, timesteps, 0.0, None)
                       for h, xs in zip(hist.tensor_split(slices), x.tensor_split(slices))]
            return torch.cat([f.result() for f in futures])

    return _single_threaded(run)


def denoise_from(model: DiffusionProposalModel, schedule: NoiseSchedule, history: TensorOrArray, x: torch.Tensor,
                 timesteps: list[int], eta: float = 0.0, generator: torch.Generator | None = None) -> torch.Tensor:
    """DDIM from a noisy batch ``x`` ``[N, 16, 3]`` at ``timesteps[0]`` down the descending ``timesteps``
    to the clean sample (the last step lands on t = -1).

    :func:`sample_actions` is this loop from pure noise; no gradients, the model's mode is restored.
    With several torch threads on the CPU the batch is split over them (:func:`parallel_slices`,
    same numbers).
    """
    if not timesteps or any(b >= a for a, b in zip(timesteps, timesteps[1:])) or timesteps[0] >= schedule.T \
            or timesteps[-1] < 0:
        raise ValueError(f"timesteps must be strictly descending within [0, {schedule.T}), got {timesteps}")
    if model.cfg.T != schedule.T:
        raise ValueError(f"model T = {model.cfg.T} differs from schedule T = {schedule.T}")
    n = x.shape[0]
    device = next(model.parameters()).device
    hist, _ = _as_tensor(history)
    hist = _batch(hist.to(device=device, dtype=torch.float32), n, 3, "history")
    x = x.to(device=device, dtype=torch.float32)
    was_training = model.training
    model.eval()
    try:
        slices = parallel_slices(n, eta, device)
        if slices > 1:
            return _ddim_parallel(model, schedule, hist, x, timesteps, slices)
        if device.type == "cpu" and n < 2 * MIN_PARALLEL_SLICE and torch.get_num_threads() > 1:
            return _single_threaded(_ddim_loop, model, schedule, hist, x, timesteps, eta, generator)
        return _ddim_loop(model, schedule, hist, x, timesteps, eta, generator)
    finally:
        model.train(was_training)


def _single_threaded(fn, *args):
    """``fn(*args)`` with one torch intra-op thread, the caller's count restored after.

    A batch too small to split (N < 2 MIN_PARALLEL_SLICE, e.g. the regulator's N_min = 32) runs on
    one thread: torch's own 2-thread split of its small ops gained 16 % on a quiet 2-core machine
    (N = 32: 85.1 -> 73.5 ms) but made it 3x slower with one other busy process (86.0 vs 254.4 ms,
    2026-12-23; calls of 8.7 s in a loaded make bench), its threads spinning while they wait for
    each other. The numbers are the same bit for bit with 1 or 2 threads (tested).
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return fn(*args)
    finally:
        torch.set_num_threads(before)


def truncated_timesteps(k: int, stride: int = 1) -> list[int]:
    """The last ``k`` DDIM timesteps, ``stride`` training steps apart: [k stride - 1, ..., stride - 1].

    ``stride = 1`` is Diffusion-ES's mutation (the tail k - 1, ..., 0 of the full 100-step grid).
    """
    if k < 1 or stride < 1:
        raise ValueError(f"k and stride must be >= 1, got k = {k}, stride = {stride}")
    return [(k - i) * stride - 1 for i in range(k)]


def renoise_denoise(model: DiffusionProposalModel, schedule: NoiseSchedule, history: TensorOrArray,
                    actions: torch.Tensor, k: int, stride: int = 1, eta: float = 0.0,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """Diffusion-ES's truncated mutation of clean action samples ``[N, 16, 3]``.

    Forward-noise to t = k stride - 1 (q(x_t | x_0) with noise from ``generator``), then denoise
    with the ``k`` DDIM steps of :func:`truncated_timesteps` back to a clean sample.
    """
    ts = truncated_timesteps(k, stride)
    if ts[0] >= schedule.T:
        raise ValueError(f"k * stride = {k * stride} exceeds the schedule's T = {schedule.T}")
    x0 = actions.to(torch.float32)
    noise_device = generator.device if generator is not None else x0.device
    eps = torch.randn(x0.shape, generator=generator, device=noise_device).to(x0.device)
    xt = schedule.add_noise(x0, eps, ts[0])
    return denoise_from(model, schedule, history, xt, ts, eta=eta, generator=generator)
