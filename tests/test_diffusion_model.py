"""Diffusion proposal model: parameter counts, schedule maths, Verlet standardiser, sampler, frames."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sah_cli.planners.diffusion.model import DiffusionProposalModel, ModelConfig, count_parameters
from sah_cli.planners.diffusion.sampler import (
    MIN_PARALLEL_SLICE,
    finite_mask,
    from_actions,
    local_to_global,
    parallel_slices,
    sample_actions,
    sample_proposals,
    to_actions,
)
from sah_cli.planners.diffusion.schedule import NoiseSchedule

torch.set_num_threads(2)


def _history(batch: int = 1, speed: float = 5.0) -> torch.Tensor:
    """A constant-speed straight ego history [B, 5, 7] at 0.5 s spacing, ending at the origin."""
    t = torch.arange(-4, 1, dtype=torch.float32) * 0.5
    h = torch.zeros(batch, 5, 7)
    h[..., 0] = speed * t
    h[..., 3] = speed
    return h


PREV2 = torch.tensor([[-2.5, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)


# --- model --------------------------------------------------------------------------------------

@pytest.mark.parametrize(("d", "expected"), [(8, 143_043), (16, 283_523), (32, 581_379)])
def test_parameter_count_matches_reference(d: int, expected: int) -> None:
    assert expected == 44 * d * d + 16_504 * d + 8_195
    assert count_parameters(DiffusionProposalModel(ModelConfig(feature_dim=d))) == expected


def test_forward_shape_and_conditioning() -> None:
    torch.manual_seed(0)
    model = DiffusionProposalModel(ModelConfig(feature_dim=16, num_layers=2)).eval()
    x = torch.randn(3, 16, 3)
    t = torch.tensor([0, 50, 99])
    eps = model(_history(3), x, t)
    assert eps.shape == (3, 16, 3)
    assert not torch.allclose(eps, model(_history(3, speed=10.0), x, t))  # history matters
    assert not torch.allclose(eps, model(_history(3), x, torch.tensor([10, 60, 20])))  # t matters


def test_attention_is_global() -> None:
    # With the reference's intended |i - j| <= 1 band, one layer could not carry token 0 to token 20;
    # plain global attention does (weights enlarged so that the effect is far above rounding).
    torch.manual_seed(0)
    layer = DiffusionProposalModel(ModelConfig(feature_dim=16, num_layers=1)).layers[0].eval()
    for p in layer.parameters():
        torch.nn.init.normal_(p, std=0.3)
    tokens = torch.randn(1, 21, 16)
    moved = tokens.clone()
    moved[0, 0] += 3.0
    with torch.no_grad():
        assert (layer(tokens)[0, -1] - layer(moved)[0, -1]).abs().max() > 1e-3


def test_inference_ffn_blocks_match_autograd_path() -> None:
    torch.manual_seed(0)
    model = DiffusionProposalModel(ModelConfig(feature_dim=16, num_layers=2)).eval()
    args = (_history(30), torch.randn(30, 16, 3), torch.randint(0, 100, (30,)))  # 630 rows: 2 blocks
    with torch.no_grad():
        fast = model(*args)
    torch.testing.assert_close(fast, model(*args), atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("d", [8, 16, 32])  # head widths 1, 2, 4 (at d = 8 a rotary pair spans two heads)
def test_inference_attention_matches_the_batched_form(d: int) -> None:
    """The batch-innermost attention of inference equals the per-sample softmax(q k^T / sqrt(d_h)) v
    (weights enlarged so that the logits pass +-20: the max subtraction matters)."""
    torch.manual_seed(1)
    layer = DiffusionProposalModel(ModelConfig(feature_dim=d, num_layers=1)).layers[0].eval()
    for p in layer.parameters():
        torch.nn.init.normal_(p, std=0.5)
    x = torch.randn(71, 21, d)
    with torch.no_grad():
        lanes, batched = layer.attend_lanes(x), layer.attend_batched(x)
        assert torch.equal(layer.attend(x), lanes)  # what inference uses
    scale = float(batched.abs().max())
    assert scale > 1.0
    torch.testing.assert_close(lanes, batched, atol=2e-6 * scale, rtol=1e-5)  # float32 rounding of O(scale) logits
    assert torch.equal(layer.attend(x), batched)  # with autograd (training): the batched form


def test_inference_attention_does_not_depend_on_the_batch() -> None:
    """A sample's attention output is the same bit for bit alone, at any position of any batch size
    (the thread slices of the sampler need it): the lanes are padded to full vectors."""
    torch.manual_seed(2)
    layer = DiffusionProposalModel(ModelConfig(feature_dim=16, num_layers=1)).layers[0].eval()
    x = torch.randn(130, 21, 16)
    with torch.no_grad():
        whole = layer.attend_lanes(x)
        for lo, hi in ((0, 1), (5, 12), (64, 128), (59, 130), (129, 130)):
            assert torch.equal(layer.attend_lanes(x[lo:hi]), whole[lo:hi]), (lo, hi)


def test_invalid_config_is_rejected() -> None:
    with pytest.raises(ValueError, match="divisible"):
        ModelConfig(feature_dim=12, num_heads=8)


# --- schedule -----------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["cosine", "scaled_linear", "linear"])
def test_alpha_bar_is_decreasing_in_unit_interval(kind: str) -> None:
    ab = NoiseSchedule(kind=kind).alpha_bars
    assert ab.shape == (100,)
    assert torch.all(ab[1:] < ab[:-1])
    assert torch.all((ab > 0) & (ab <= 1))


def test_default_schedule_reaches_pure_noise() -> None:
    sched = NoiseSchedule()
    assert sched.kind == "cosine"
    assert sched.alpha_bars[-1] < 1e-3
    # The reference's scaled_linear keeps 70 % of the signal at t = 99 (sah_drive_facts.md §2.6).
    assert NoiseSchedule(kind="scaled_linear").alpha_bars[-1].item() == pytest.approx(0.4846, abs=1e-4)


def test_unknown_kind_names_the_options() -> None:
    with pytest.raises(ValueError, match="cosine, scaled_linear, linear"):
        NoiseSchedule(kind="sigmoid")  # type: ignore[arg-type]


def test_add_noise_then_predict_x0_recovers_x0() -> None:
    g = torch.Generator().manual_seed(1)
    sched = NoiseSchedule()
    x0 = 0.1 * torch.randn(6, 16, 3, generator=g, dtype=torch.float64)
    eps = torch.randn(6, 16, 3, generator=g, dtype=torch.float64)
    t = torch.tensor([0, 10, 50, 80, 95, 98])
    torch.testing.assert_close(sched.predict_x0(sched.add_noise(x0, eps, t), eps, t), x0, atol=1e-9, rtol=0)


@pytest.mark.parametrize(("t", "t_prev"), [(99, 79), (50, 40), (9, -1)])
def test_ddim_step_with_true_eps_lands_on_forward_marginal(t: int, t_prev: int) -> None:
    g = torch.Generator().manual_seed(2)
    sched = NoiseSchedule()
    x0 = 0.1 * torch.randn(4, 16, 3, generator=g, dtype=torch.float64)  # inside the +-1 clip
    eps = torch.randn(4, 16, 3, generator=g, dtype=torch.float64)
    step = sched.ddim_step(sched.add_noise(x0, eps, t), eps, t, t_prev, eta=0.0)
    expected = x0 if t_prev < 0 else sched.add_noise(x0, eps, t_prev)
    torch.testing.assert_close(step.prev_sample, expected, atol=1e-9, rtol=0)
    torch.testing.assert_close(step.pred_x0, x0, atol=1e-9, rtol=0)


def test_ddim_clips_x0() -> None:
    sched = NoiseSchedule(clip_x0=1.0)
    xt = torch.full((1, 16, 3), 5.0)
    assert sched.ddim_step(xt, torch.zeros_like(xt), 50, 40).pred_x0.abs().max() <= 1.0


def test_timesteps_descend_and_start_at_pure_noise() -> None:
    sched = NoiseSchedule()
    assert sched.timesteps(10) == [99, 89, 79, 69, 59, 49, 39, 29, 19, 9]
    assert sched.timesteps(100) == list(range(99, -1, -1))
    for n in (1, 3, 5, 7, 20):
        ts = sched.timesteps(n)
        assert len(ts) == n and ts[0] == 99 and all(a > b >= 0 for a, b in zip(ts, ts[1:]))
    with pytest.raises(ValueError):
        sched.timesteps(0)


# --- Verlet standardiser ------------------------------------------------------------------------

def test_verlet_round_trip_is_exact() -> None:
    g = torch.Generator().manual_seed(3)
    future = torch.cumsum(torch.rand(5, 16, 3, generator=g, dtype=torch.float64), dim=1)
    prev2 = torch.randn(5, 2, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(from_actions(to_actions(future, prev2), prev2), future, atol=1e-9, rtol=0)
    fut_np = future.numpy()
    out = from_actions(to_actions(fut_np, prev2.numpy()), prev2.numpy())
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, fut_np, atol=1e-9, rtol=0)


def test_constant_velocity_gives_zero_actions_with_matched_spacing() -> None:
    # prev2 at -0.5 s and 0 s (5 m/s): a 5 m/s straight future is the Verlet prior itself.
    future = torch.zeros(1, 16, 3, dtype=torch.float64)
    future[0, :, 0] = 2.5 * torch.arange(1, 17)
    torch.testing.assert_close(to_actions(future, PREV2), torch.zeros(1, 16, 3, dtype=torch.float64))


# --- sampler ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def model16() -> DiffusionProposalModel:
    torch.manual_seed(0)
    return DiffusionProposalModel(ModelConfig(feature_dim=16))


def test_sampler_shapes_and_determinism(model16: DiffusionProposalModel) -> None:
    sched = NoiseSchedule()

    def draw(seed: int, history: torch.Tensor, eta: float = 0.0) -> torch.Tensor:
        gen = torch.Generator().manual_seed(seed)
        return sample_proposals(model16, sched, history, PREV2, 8, steps=3, eta=eta, generator=gen)

    a = draw(7, _history()[0])
    assert a.shape == (8, 16, 3) and a.dtype == torch.float64
    assert torch.equal(a, draw(7, _history()))  # [5, 7] and [1, 5, 7] are the same input
    assert not torch.allclose(a, draw(8, _history()))
    assert torch.equal(draw(7, _history(), eta=1.0), draw(7, _history(), eta=1.0))
    assert finite_mask(a).all()
    assert model16.training  # the sampler restores the caller's mode


def test_batch_split_over_threads_gives_the_same_numbers(model16: DiffusionProposalModel) -> None:
    """With 2 torch threads the DDIM loop runs the batch as 2 slices in 2 threads: bit for bit the
    numbers of one thread and one batch (uneven slices included); the caller's thread count and
    training mode come back."""
    cpu = torch.device("cpu")
    sched = NoiseSchedule()
    n = 2 * MIN_PARALLEL_SLICE + 7
    before = torch.get_num_threads()
    try:
        draws = {}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            assert parallel_slices(n, 0.0, cpu) == threads
            gen = torch.Generator().manual_seed(3)
            draws[threads] = sample_actions(model16, sched, _history(), n, steps=3, generator=gen)
            assert torch.get_num_threads() == threads and model16.training
        assert torch.equal(draws[1], draws[2])
        torch.set_num_threads(2)
        assert parallel_slices(n, 0.5, cpu) == 1  # eta > 0: the step noise is drawn for the whole batch
        assert parallel_slices(MIN_PARALLEL_SLICE + 1, 0.0, cpu) == 1  # too small to split
        assert parallel_slices(n, 0.0, torch.device("meta")) == 1  # not the CPU
    finally:
        torch.set_num_threads(before)


def test_a_batch_too_small_to_split_runs_on_one_thread(model16: DiffusionProposalModel, monkeypatch) -> None:
    """N < 2 MIN_PARALLEL_SLICE: the DDIM loop sees one torch thread (torch's own split of small ops
    collapses under load); the numbers equal a one-thread caller's and the caller's count comes back."""
    import sah_cli.planners.diffusion.sampler as sampler_mod

    seen: list[int] = []
    loop = sampler_mod._ddim_loop

    def spy(*args):
        seen.append(torch.get_num_threads())
        return loop(*args)

    monkeypatch.setattr(sampler_mod, "_ddim_loop", spy)
    sched = NoiseSchedule()
    n = 2 * MIN_PARALLEL_SLICE - 1
    before = torch.get_num_threads()
    try:
        draws = {}
        for threads in (1, 2):
            torch.set_num_threads(threads)
            draws[threads] = sample_actions(model16, sched, _history(), n, steps=2,
                                            generator=torch.Generator().manual_seed(5))
            assert torch.get_num_threads() == threads
        assert seen == [1, 1] and torch.equal(draws[1], draws[2])
    finally:
        torch.set_num_threads(before)


@pytest.mark.slow  # about 40 s on 2 cores (2 minutes when they are shared); `make test-full`
def test_tiny_model_overfits_one_batch() -> None:
    torch.manual_seed(0)
    model = DiffusionProposalModel(ModelConfig(feature_dim=8, num_layers=2, ffn_dim=64, dropout=0.0))
    sched = NoiseSchedule()
    g = torch.Generator().manual_seed(4)
    history = _history(8) + 0.1 * torch.randn(8, 5, 7, generator=g)
    x0 = 0.05 * torch.randn(8, 16, 3, generator=g)
    eps = torch.randn(8, 16, 3, generator=g)
    t = torch.randint(0, 100, (8,), generator=g)
    xt = sched.add_noise(x0, eps, t)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(300):
        loss = torch.mean((model(history, xt, t) - eps) ** 2)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 5


def test_golden_sampled_actions(model16: DiffusionProposalModel) -> None:
    # Golden numbers, computed once. The first pins the sampler maths (noise draw, trailing
    # timesteps, DDIM update, x0 clipping) on a torch.manual_seed(0) d = 16 model; the untrained
    # model predicts eps ~ 0, so the second pins its forward pass directly. A change to either
    # moves them; re-pin only for an intended change of the maths.
    gen = torch.Generator().manual_seed(0)
    actions = sample_actions(model16, NoiseSchedule(), _history(), 4, steps=5, generator=gen)
    assert actions.shape == (4, 16, 3)
    assert actions.abs().sum().item() == pytest.approx(190.817596, rel=1e-4)
    x = torch.randn(2, 16, 3, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        eps = model16.eval()(_history(2), x, torch.tensor([10, 90]))
    model16.train()
    assert eps.abs().sum().item() == pytest.approx(0.408429205, rel=1e-4)


# --- frames -------------------------------------------------------------------------------------

def test_local_to_global_straight_line_on_rotated_ego() -> None:
    local = np.zeros((2, 16, 3))
    local[:, :, 0] = 2.5 * np.arange(1, 17)  # 5 m/s straight ahead
    local[1, :, 1] = 0.1 * np.arange(1, 17)  # slight drift left on the second sample
    ego = np.array([10.0, -5.0, math.pi / 2])
    out = local_to_global(local, ego)
    assert out.shape == (2, 81, 3)
    np.testing.assert_allclose(out[:, 0], np.tile(ego, (2, 1)), atol=1e-12)
    t = 0.1 * np.arange(81)
    # Facing +y: forward motion is +y in the world frame, left drift is -x.
    np.testing.assert_allclose(out[0, :, 0], 10.0, atol=1e-12)
    np.testing.assert_allclose(out[0, :, 1], -5.0 + 5.0 * t, atol=1e-12)
    np.testing.assert_allclose(out[1, :, 0], 10.0 - 0.2 * t, atol=1e-12)
    np.testing.assert_allclose(out[:, :, 2], math.pi / 2, atol=1e-12)


def test_local_to_global_interpolates_unwrapped_heading() -> None:
    local = np.zeros((1, 16, 3))
    local[0, :, 2] = np.linspace(0.2, 3.2, 16)  # crosses +pi locally at the end
    out = local_to_global(torch.from_numpy(local), np.array([0.0, 0.0, 3.0]))
    expected = np.interp(0.1 * np.arange(81), 0.5 * np.arange(17), np.concatenate([[0.0], local[0, :, 2]]))
    np.testing.assert_allclose(np.cos(out[0, :, 2]), np.cos(expected + 3.0), atol=1e-12)
    assert np.all(np.abs(out[0, :, 2]) <= math.pi)


def test_finite_mask_flags_bad_samples() -> None:
    poses = torch.zeros(4, 16, 3)
    poses[1, 3, 0] = float("nan")
    poses[3, 0, 2] = float("inf")
    assert finite_mask(poses).tolist() == [True, False, True, False]
