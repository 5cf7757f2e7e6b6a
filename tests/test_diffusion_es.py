"""Diffusion-ES: the selection, the mutation schedule, the generation loop (pure functions on
constructed populations), the truncated renoise-denoise, the scorer's aggregation, the warm start,
the configs, and short closed-loop runs (fallback to PDM, NaN samples, determinism, the CLI)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

import sah_cli.planners.diffusion_es.planner as des_planner
from sah_cli.cli.main import compose, main
from sah_cli.planners.diffusion.checkpoint import load_checkpoint
from sah_cli.planners.diffusion.sampler import from_actions, renoise_denoise, truncated_timesteps
from sah_cli.planners.diffusion_es.config import des_config_from_dict
from sah_cli.planners.diffusion_es.planner import LEARNING, RULE, pdm_proposal_actions
from sah_cli.planners.diffusion_es.scorer import MULTIPLICATIVE, multiplicative_scores
from sah_cli.planners.diffusion_es.search import evolve, mutation_schedule, select, selection_probabilities
from sah_cli.planners.pdm.scorer import ScoreResult
from sah_cli.planners.registry import build_planner, check_planner, stores_commands
from sah_cli.sim.controllers import build_controller
from sah_cli.sim.loop import run_scenario
from sah_cli.sim.observations import build_observation
from sah_cli.types import SahError

#: A small search for the closed-loop tests (the warm start needs more than 15 members).
SMALL = ("planner.search.population=20", "planner.search.iterations=2", "planner.search.initial_steps=2")


def planner_dict(name: str = "diffusion_es", *overrides: str) -> dict:
    cfg = compose("simulate", [f"planner={name}", *overrides])
    return OmegaConf.to_container(cfg.planner, resolve=True)


# ------------------------------------------------------------------------------------------ selection
def test_selection_probabilities_are_a_softmax_of_temperature_times_score():
    p = selection_probabilities(np.array([100.0, 90.0, 90.0, 0.0]), 0.1)
    w = np.exp([10.0, 9.0, 9.0, 0.0])
    assert np.allclose(p, w / w.sum()) and math.isclose(p.sum(), 1.0)
    assert math.isclose(p[0] / p[1], math.e)  # the facts file: a score of 100 weighs e x one of 90
    assert np.allclose(selection_probabilities(np.array([3.0, 7.0, 5.0]), 0.0), 1 / 3)  # temperature 0: uniform
    # large scores do not overflow (the maximum is subtracted)
    assert np.allclose(selection_probabilities(np.array([1e4, 1e4 - 10.0]), 1.0), [1 / (1 + math.exp(-10)),
                                                                                   1 / (1 + math.exp(10))])


def test_non_finite_members_are_never_selected():
    p = selection_probabilities(np.array([50.0, np.nan, -np.inf, 60.0, np.inf * 0]), 0.1)
    assert p[1] == p[2] == p[4] == 0.0 and math.isclose(p[0] + p[3], 1.0)
    idx = select(p, 1000, torch.Generator().manual_seed(0))
    assert set(idx.tolist()) <= {0, 3} and (idx == 3).mean() > 0.6  # e^1 : 1 -> 0.73 expected
    with pytest.raises(ValueError, match="no member has a finite score"):
        selection_probabilities(np.array([np.nan, -np.inf]), 0.1)


def test_mutation_schedule_is_the_truncated_linspace():
    assert mutation_schedule(20) == [5, 4, 4, 4, 4, 3, 3, 3, 3, 3, 2, 2, 2, 2, 2, 1, 1, 1, 1, 1]
    assert sum(mutation_schedule(20)) == 51  # 100 + 51 = 151 denoiser passes per replan (facts 1.6)
    assert mutation_schedule(5) == [5, 4, 3, 2, 1]
    assert mutation_schedule(1) == [5] and mutation_schedule(0) == []
    assert mutation_schedule(3, 8, 2) == [8, 5, 2]
    with pytest.raises(ValueError):
        mutation_schedule(4, 0, 1)


def test_truncated_timesteps():
    assert truncated_timesteps(5) == [4, 3, 2, 1, 0] and truncated_timesteps(1) == [0]
    assert truncated_timesteps(3, stride=4) == [11, 7, 3]
    with pytest.raises(ValueError):
        truncated_timesteps(0)


# ------------------------------------------------------------------------------------------ the loop
def _toy(target: float = 3.0):
    """1-D members, score -|x - target| x 10, mutation: a Gaussian step of size k / 10."""
    gen = torch.Generator().manual_seed(1)
    calls = []

    def score(x):
        return -10.0 * np.abs(x[:, 0].numpy() - target)

    def mutate(x, k):
        calls.append(k)
        return x + 0.1 * k * torch.randn(x.shape, generator=gen, dtype=x.dtype)

    return score, mutate, calls


def test_evolve_climbs_towards_the_best_and_uses_the_schedule():
    score, mutate, calls = _toy()
    pop = torch.linspace(-5, 5, 64, dtype=torch.float64)[:, None]
    res = evolve(pop, score(pop), score, mutate, mutation_schedule(20), 1.0, torch.Generator().manual_seed(0))
    assert calls == mutation_schedule(20) and res.generations == 20
    assert res.population.shape == pop.shape and len(res.best_per_generation) == 21
    assert abs(float(res.population[:, 0].mean()) - 3.0) < 0.3  # the population moved to the optimum
    assert res.best_per_generation[-1] > -2.0


def test_evolve_stops_when_a_generation_has_no_finite_score_and_keeps_the_last_good_one():
    score, mutate, _ = _toy()
    pop = torch.linspace(-5, 5, 8, dtype=torch.float64)[:, None]
    res = evolve(pop, score(pop), score, lambda x, k: torch.full_like(x, float("nan")), [5, 4, 3], 0.1,
                 torch.Generator().manual_seed(0))
    assert res.generations == 1 and torch.equal(res.population, pop) and np.isfinite(res.scores).all()
    assert np.isnan(res.best_per_generation[1])
    # an initial population without any finite score runs no generation at all
    res = evolve(pop, np.full(8, -np.inf), score, mutate, [5, 4], 0.1, torch.Generator().manual_seed(0))
    assert res.generations == 0


# ------------------------------------------------------------------------------------------ sampler
def test_renoise_denoise_is_deterministic_under_a_generator_and_small_at_k1():
    model, meta = load_checkpoint("builtin:d16_mini.pt")
    hist = torch.zeros(5, 7)
    hist[:, 3] = 10.0  # driving straight at 10 m/s
    x0 = torch.zeros(6, 16, 3)
    a = renoise_denoise(model, meta.schedule, hist, x0, 3, generator=torch.Generator().manual_seed(4))
    b = renoise_denoise(model, meta.schedule, hist, x0, 3, generator=torch.Generator().manual_seed(4))
    c = renoise_denoise(model, meta.schedule, hist, x0, 3, generator=torch.Generator().manual_seed(5))
    assert a.shape == (6, 16, 3) and torch.equal(a, b) and not torch.equal(a, c)
    small = renoise_denoise(model, meta.schedule, hist, x0, 1, generator=torch.Generator().manual_seed(4))
    big = renoise_denoise(model, meta.schedule, hist, x0, 50, generator=torch.Generator().manual_seed(4))
    assert float((small - x0).abs().mean()) < float((big - x0).abs().mean())
    with pytest.raises(ValueError, match="exceeds"):
        renoise_denoise(model, meta.schedule, hist, x0, 30, stride=4)


def test_warm_start_actions_decode_back_to_the_pdm_poses():
    from sah_cli.geometry import to_local

    ego = np.array([10.0, -4.0, 0.7])
    t = np.arange(81) * 0.1
    # two proposals: straight at 8 m/s and a gentle left curve; world frame, from the ego pose
    local = np.zeros((2, 81, 3))
    local[0, :, 0] = 8.0 * t
    local[1, :, 0], local[1, :, 1], local[1, :, 2] = 8.0 * t, 0.05 * t**2, np.arctan(0.1 * t / 8.0)
    from sah_cli.geometry import to_global

    world = to_global(local, ego)
    prev2 = torch.tensor([[-4.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    scale = torch.tensor([0.2, 0.13, 0.015], dtype=torch.float64)
    actions = pdm_proposal_actions(world, ego, prev2, scale, 0.1)
    assert actions.shape == (2, 16, 3) and actions.dtype == torch.float32
    back = from_actions(actions.double(), prev2.double(), scale).numpy()
    assert np.allclose(back, to_local(world[:, 5::5], ego), atol=1e-3)
    with pytest.raises(ValueError, match="8 s"):
        pdm_proposal_actions(world[:, :41], ego, prev2, scale, 0.1)


# ------------------------------------------------------------------------------------------ scorer
def test_scorer_multiplies_the_weighted_average_by_the_multiplicative_metrics():
    terms = {name: np.ones(4) for name in MULTIPLICATIVE}
    terms["no_at_fault_collision"] = np.array([1.0, 0.0, 1.0, 0.5])
    terms["speed_limit"] = np.array([1.0, 1.0, 0.8, 1.0])
    res = ScoreResult(np.array([90.0, 95.0, 80.0, 100.0]), terms)
    assert np.allclose(multiplicative_scores(res), [90.0, 0.0, 64.0, 50.0])


def test_scorer_config_has_the_diffusion_es_weights():
    cfg = des_config_from_dict(planner_dict())
    s = cfg.scorer
    assert (s.progress_weight, s.ttc_weight, s.comfort_weight, s.lane_following_weight, s.proximity_weight) == \
        (2.0, 5.0, 5.0, 1.0, 5.0)
    assert s.scale == 100.0 and s.ttc_min_speed == 1.5 and s.comfort.max_abs_lon_jerk == 3.0
    assert (s.direction_compliance, s.direction_violation) == (2.0, 6.0)  # Diffusion-ES's (SAH-Drive: 6 / 12 m)
    assert cfg.rule.scorer == s  # the rule step's context is scored alike


# ------------------------------------------------------------------------------------------ config
def test_configs_have_the_facts_defaults_and_the_fast_one_changes_only_the_budget():
    cfg = des_config_from_dict(planner_dict())
    s = cfg.search
    assert (s.population, s.iterations, s.temperature, s.mutation_k_start, s.mutation_k_end, s.initial_steps,
            s.warm_start) == (128, 20, 0.1, 5, 1, 100, True)
    assert cfg.replan_every == 5 and cfg.controller == "command_replay" and cfg.num_rule_proposals == 15
    assert cfg.rule.proposals.proposal_steps == 40 and cfg.rule.proposals.output_steps == 80
    base, fast = planner_dict("diffusion_es"), planner_dict("diffusion_es_fast")
    assert {k for k in set(base) | set(fast) if base.get(k) != fast.get(k)} == {"name", "search"}
    assert {k for k in base["search"] if base["search"][k] != fast["search"][k]} == \
        {"population", "iterations", "initial_steps"}
    assert stores_commands(base) and stores_commands(fast)
    check_planner(base)  # builds (loads the shipped checkpoint) without a scenario


@pytest.mark.parametrize("override, text", [
    ("planner.search.population=15", "planner.search.population"),
    ("planner.search.temperature=-1", "planner.search.temperature"),
    ("planner.search.mutation_k_start=0", "planner.search.mutation_k_start"),
    ("planner.search.mutation_stride=30", "mutation_k_start x mutation_stride"),
    ("planner.replan_every=50", "planner.replan_every"),
    ("+planner.search.bogus=1", "unknown key(s) bogus"),
    ("planner.scorer=sah", "Diffusion-ES needs kind diffusion_es"),
    ("model.checkpoint=/nonexistent/x.pt", "sah train model=d16"),
])
def test_bad_config_is_one_line_and_exit_2(override, text, tmp_path, capsys):
    rc = main(["simulate", "--split", "interplan", "split.per_type=1", "split.limit=1", "planner=diffusion_es",
               override, "--out", str(tmp_path / "x")])
    assert rc == 2
    err = capsys.readouterr().err
    assert text in err and err.strip().count("\n") == 0
    assert not (tmp_path / "x" / "rows").exists()


def test_a_population_without_warm_start_may_be_small():
    cfg = des_config_from_dict(planner_dict("diffusion_es", "planner.search.population=4",
                                            "planner.search.warm_start=false"))
    assert cfg.search.population == 4
    with pytest.raises(SahError, match="population"):
        des_config_from_dict(planner_dict("diffusion_es", "planner.search.population=4"))


# ------------------------------------------------------------------------------------------ closed loop
def _closed_loop(scenario, *overrides: str, steps: int = 6):
    cfg = planner_dict("diffusion_es", *SMALL, *overrides)
    planner = build_planner(cfg, scenario)
    run, info = run_scenario(scenario, planner, build_observation("interplan"), build_controller(cfg["controller"]),
                             max_steps=steps)
    return planner, run, info


def test_closed_loop_replans_every_5_and_chooses_the_joint_argmax(small_interplan):
    planner, run, info = _closed_loop(small_interplan[3], steps=11)
    replans = [f for f in info.frames if f["replan"]]
    assert [f["iteration"] for f in replans] == [0, 5, 10] and planner.stats.learning_steps == 3
    assert all(f["generations"] == 2 for f in replans) and np.isfinite(run.ego).all()
    assert all(np.isfinite(f["best_score"]) and f["best_score"] >= f["best_pdm"] for f in replans)
    chosen = [f["chosen"] for f in replans]
    # a PDM proposal winning the argmax is the search's own choice, not a fallback (that is counted
    # only when no diffusion member is left: the NaN test below)
    assert planner.stats.rule_fallbacks == 0
    assert [m for m, f in zip(info.modes, info.frames) if f["replan"]] == \
        [RULE if c.startswith("pdm") else LEARNING for c in chosen]


def test_same_seed_same_run_other_seed_other_search(small_interplan):
    sc = small_interplan[4]
    _, a, ia = _closed_loop(sc)
    _, b, ib = _closed_loop(sc)
    assert np.array_equal(a.ego, b.ego)
    assert [f["best_score"] for f in ia.frames] == [f["best_score"] for f in ib.frames]
    pa, _, _ = _closed_loop(sc, steps=1)
    pb, _, _ = _closed_loop(sc, "planner.seed=7", steps=1)
    # the logged candidates: the 15 PDM proposals (seed-independent), then the best diffusion members
    ta, tb = pa.last_trajectory.proposals, pb.last_trajectory.proposals
    assert np.array_equal(ta[:15], tb[:15]) and not np.array_equal(ta[15:], tb[15:])


def _nan_rows(fn, rows):
    def wrapped(*args, **kwargs):
        out = fn(*args, **kwargs).clone()
        out[rows] = float("nan")
        return out
    return wrapped


def test_nan_samples_are_dropped_and_the_choice_falls_back_to_a_pdm_proposal(small_interplan, monkeypatch):
    sc = small_interplan[0]
    # half of every batch NaN: dropped, never selected, the run goes on
    monkeypatch.setattr(des_planner, "sample_actions", _nan_rows(des_planner.sample_actions, slice(0, None, 2)))
    monkeypatch.setattr(des_planner, "renoise_denoise", _nan_rows(des_planner.renoise_denoise, slice(0, None, 2)))
    planner, run, info = _closed_loop(sc, steps=6)
    assert planner.stats.dropped_samples == 2 * 10  # 10 of 20 final members, at the two replans
    assert np.isfinite(run.ego).all() and all(f["generations"] == 2 for f in info.frames if f["replan"])
    # no usable diffusion member at all (no warm start): the best PDM proposal is the output
    monkeypatch.setattr(des_planner, "sample_actions", _nan_rows(des_planner.sample_actions, slice(None)))
    monkeypatch.setattr(des_planner, "renoise_denoise", _nan_rows(des_planner.renoise_denoise, slice(None)))
    planner, run, info = _closed_loop(sc, "planner.search.warm_start=false", steps=6)
    replans = [f for f in info.frames if f["replan"]]
    assert all(f["chosen"].startswith("pdm") and f["generations"] == 0 for f in replans)
    assert planner.stats.rule_fallbacks == 2 and planner.stats.dropped_samples == 2 * 20
    assert set(info.modes) == {RULE} and np.isfinite(run.ego).all()
    assert all(f["best_score"] == f["best_pdm"] for f in replans)


def test_cli_smoke_run_writes_a_row(cache_dir, tmp_path):
    out = tmp_path / "run"
    rc = main(["simulate", "--split", "interplan", "split.per_type=1", "split.limit=1", "max_steps=6",
               "planner=diffusion_es_fast", *SMALL, f"cache_dir={cache_dir}", "--out", str(out)])
    assert rc == 0
    import pandas as pd

    row = pd.read_csv(out / "results.csv").iloc[0]
    assert row["status"] == "ok" and row["planner"] == "diffusion_es_fast" and row["controller"] == "command_replay"
    assert row["learning_steps"] == 2 and row["planner_calls"] == 6 and 0.0 <= row["learning_activation"] <= 1.0
