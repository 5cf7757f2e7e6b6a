"""SAH-Drive: the decision neuron, the rules, the regulator, the fusion, the schedule (pure functions
on constructed score sequences), the config checks, and short closed-loop runs of every variant."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from sah_cli.cli.main import compose, main
from sah_cli.planners.hybrid.config import NeuronConfig, RegulatorConfig, SAHDriveConfig, ScheduleConfig
from sah_cli.planners.hybrid.fusion import fuse_poses, fusion_weights
from sah_cli.planners.hybrid.neuron import (LEARNING, RULE, DecisionState, decide_full, learning_step_decision,
                                            stdp_delta, stdp_update)
from sah_cli.planners.hybrid.regulator import next_num_proposals
from sah_cli.planners.hybrid.schedule import steps_at
from sah_cli.planners.registry import SAH_VARIANTS, build_planner
from sah_cli.sim.controllers import build_controller
from sah_cli.sim.loop import run_scenario
from sah_cli.sim.observations import build_observation
from sah_cli.types import SahError

CFG = SAHDriveConfig()


def planner_dict(name: str = "sah_drive", *overrides: str) -> dict:
    cfg = compose("simulate", [f"planner={name}", *overrides])
    return OmegaConf.to_container(cfg.planner, resolve=True)


# ------------------------------------------------------------------------------------------ neuron
@pytest.mark.parametrize("score, delta", [(100, 0.967), (95, 0.951), (90, 0.905), (87, 0.779), (86, 0.607),
                                          (85.5, 0.368), (84, -0.303), (80, -0.452), (73, -0.480), (0, -0.497)])
def test_stdp_delta_matches_hand_computed_values(score, delta):
    # dt = 1 / (score - 85); potentiation exp(-|dt| / 2), depression -0.5 exp(-|dt| / 2)
    assert stdp_delta(score, NeuronConfig()) == pytest.approx(delta, abs=5e-4)


def test_stdp_update_clips_and_a_score_at_s1_changes_nothing():
    nc = NeuronConfig()
    w_r, w_c = stdp_update(0.5, 0.5, p=100.0, d=84.0, cfg=nc)
    assert w_c == pytest.approx(1.0) and w_r == pytest.approx(0.5 - 0.3033, abs=1e-4)
    w_r, w_c = stdp_update(0.1, 0.95, p=85.0, d=20.0, cfg=nc)
    assert w_c == 0.95 and w_r == 0.0  # exactly s1: no change (no warning either: the next test)


@pytest.mark.filterwarnings("error")
def test_stdp_at_s1_warns_nothing():
    assert stdp_delta(85.0, NeuronConfig()) == 0.0


def _run(state: DecisionState, scores, agents: int = 0, red: bool = False, cfg: SAHDriveConfig = CFG):
    states = []
    for p, d in scores:
        state = learning_step_decision(state, p, d, agents, red, cfg)
        states.append(state)
    return states


def test_trapped_after_n_p_consecutive_poor_steps():
    # both below 80 but above the poor line 73, neuron weights driven to 0/0 -> no rule fires until trapped
    start = DecisionState.initial(CFG)
    states = _run(start, [(76.0, 77.0)] * 6, agents=10)  # many agents ahead: only "trapped" may switch
    assert [s.trapped_count for s in states] == [1, 2, 3, 4, 5, 6]
    assert [s.trapped for s in states] == [False, False, False, False, True, True]
    assert [s.label for s in states[:4]] == [RULE] * 4 and states[4].label == LEARNING
    assert states[4].diffusion_every == CFG.schedule.diffusion_every_learning
    # one step with a score at 80 or above resets the counter and the flag
    after = learning_step_decision(states[-1], 81.0, 77.0, 10, False, CFG)
    assert after.trapped_count == 0 and not after.trapped


def test_excellent_pdm_after_n_e_steps_returns_to_rule():
    # learning, the neuron favouring learning: P above 93 counts; the 7th decision sees count 6 -> rule
    cfg = replace(CFG, neuron=replace(CFG.neuron, s1=99.5))  # P, D below s1: both weights fall to 0 ...
    state = replace(DecisionState.initial(cfg), label=LEARNING, diffusion_every=5, w_learning=0.0, w_rule=0.0)
    states = _run(state, [(94.0, 96.0)] * 7, cfg=cfg)  # ... so "both < 0.01" keeps choosing learning
    assert [s.excellent_count for s in states] == [1] * 7  # the learning switch resets it, then P > 93 counts
    assert [s.label for s in states] == [LEARNING] * 7
    # with the learning switch blocked by the agents gate the counter runs up and fires at 6
    states = _run(state, [(94.0, 96.0)] * 7, agents=5, cfg=cfg)
    assert [s.excellent_count for s in states] == [1, 2, 3, 4, 5, 6, 7]
    assert [s.label for s in states] == [LEARNING] * 6 + [RULE]
    assert states[-1].diffusion_every == cfg.schedule.diffusion_every_rule


def test_red_light_forces_rule_unless_pdm_is_poor():
    state = replace(DecisionState.initial(CFG), label=LEARNING, diffusion_every=5)
    assert decide_full(state, 90.0, 99.0, 0, True, CFG).label == RULE
    poor = decide_full(state, 60.0, 99.0, 0, True, CFG)
    assert poor.label == LEARNING and poor.diffusion_every == 5


def test_agents_gate_blocks_the_switch_to_learning():
    state = DecisionState.initial(CFG)
    assert decide_full(state, 60.0, 95.0, 3, False, CFG).label == LEARNING  # PDM poor, 3 agents ahead
    assert decide_full(state, 60.0, 95.0, 4, False, CFG).label == RULE  # 4 agents: stays


def test_score_rule_and_confident_frequency():
    state = DecisionState.initial(CFG)
    low = decide_full(state, 60.0, 90.0, 0, False, CFG)
    high = decide_full(state, 60.0, 97.0, 0, False, CFG)
    assert low.label == high.label == LEARNING
    assert low.diffusion_every == 5 and high.diffusion_every == 10  # D > 95 keeps 1 Hz
    # diffusion poor, PDM not: rule
    back = decide_full(replace(low, w_learning=1.0, w_rule=0.0), 80.0, 60.0, 0, False, CFG)
    assert back.label == RULE and back.diffusion_every == 10


def test_hysteresis_when_no_rule_fires():
    # P, D ordinary (73 < . ) with equal weights strictly between the tie bounds: nothing fires
    for label in (RULE, LEARNING):
        state = replace(DecisionState.initial(CFG), label=label, diffusion_every=7, w_learning=0.4, w_rule=0.4)
        out = decide_full(state, 80.0, 80.0, 0, False, CFG)
        assert out.label == label and out.diffusion_every == 7


def test_neuron_prefers_the_planner_with_the_larger_weight():
    state = replace(DecisionState.initial(CFG), w_learning=0.8, w_rule=0.2)
    assert decide_full(state, 80.0, 80.0, 0, False, CFG).label == LEARNING
    state = replace(DecisionState.initial(CFG), label=LEARNING, w_learning=0.2, w_rule=0.8)
    assert decide_full(state, 80.0, 80.0, 0, False, CFG).label == RULE


@pytest.mark.parametrize("mode, force, scores, label", [
    ("score_rule", "none", [(60.0, 90.0)], LEARNING),
    ("score_rule", "none", [(90.0, 60.0)], RULE),
    ("neuron_only", "none", [(80.0, 99.0)], LEARNING),  # w_r up, w_c down
    ("scenario_rule", "none", [(60.0, 60.0)] * 4, RULE),  # not trapped yet
    ("scenario_rule", "none", [(60.0, 60.0)] * 5, LEARNING),
    ("full", "rule", [(60.0, 99.0)], RULE),
    ("full", "learning", [(99.0, 60.0)], LEARNING),
])
def test_ablation_modes(mode, force, scores, label):
    cfg = replace(CFG, decision=mode, force=force)
    assert _run(DecisionState.initial(cfg), scores, cfg=cfg)[-1].label == label


# ------------------------------------------------------------------------------------------ regulator, fusion
def test_regulator_sequence_and_clipping():
    cfg = RegulatorConfig()
    n, seq = 256, []
    for best in (99, 99, 99, 99, 97, 98, 50, 50, 50):
        n = next_num_proposals(n, best, cfg)
        seq.append(n)
    assert seq == [128, 64, 32, 32, 64, 64, 128, 256, 256]
    assert next_num_proposals(64, float("nan"), cfg) == 64


def test_fusion_weights():
    w_rule, w_learning = fusion_weights(90.0, 90.5, 5.0)
    assert w_learning == pytest.approx(0.924, abs=5e-4) and w_rule + w_learning == pytest.approx(1.0)
    assert fusion_weights(91.0, 90.0, 5.0)[0] == pytest.approx(0.9933, abs=5e-5)
    assert fusion_weights(0.0, 1e6, 5.0) == (0.0, 1.0)  # stabilised by s_max: no overflow


def test_fusion_blends_headings_across_pi():
    a = np.array([[0.0, 0.0, math.pi - 0.1], [1.0, 0.0, math.pi - 0.1]])
    b = np.array([[0.0, 2.0, -math.pi + 0.1], [1.0, 2.0, -math.pi + 0.1]])
    out = fuse_poses(a, b, 0.5)
    assert np.allclose(out[:, 1], 1.0)
    assert np.allclose(np.abs(out[:, 2]), math.pi)  # not 0, as a linear blend would give
    assert np.allclose(fuse_poses(a, b, 1.0), a)


# ------------------------------------------------------------------------------------------ schedule
def test_schedule_per_label():
    sc = ScheduleConfig()
    rule = [steps_at(i, RULE, 10, sc) for i in range(20)]
    assert [i for i, s in enumerate(rule) if s.replan] == [0, 5, 10, 15]
    assert [i for i, s in enumerate(rule) if s.rule] == [0, 5, 10, 15]
    assert [i for i, s in enumerate(rule) if s.learning] == [0, 10]
    fast = [steps_at(i, LEARNING, 5, sc) for i in range(20)]
    assert [i for i, s in enumerate(fast) if s.learning] == [0, 5, 10, 15]
    assert [i for i, s in enumerate(fast) if s.rule] == [0, 5, 10, 15]
    slow = [steps_at(i, LEARNING, 10, sc) for i in range(20)]
    assert [i for i, s in enumerate(slow) if s.rule] == [0, 10]  # the replan at 5 and 15 does nothing


# ------------------------------------------------------------------------------------------ config
def test_variant_configs_compose_and_change_only_their_key():
    base = planner_dict("sah_drive")
    assert base["rule"]["scorer"] == "sah" and base["model"]["name"] == "d16" and base["controller"] == "command_replay"
    changed = {"sah_rule_only": {"force": "rule"}, "sah_learning_only": {"force": "learning"},
               "sah_score_rule": {"decision": "score_rule"}, "sah_scenario_rule": {"decision": "scenario_rule"},
               "sah_neuron_only": {"decision": "neuron_only"}}
    for name, keys in changed.items():
        cfg = planner_dict(name)
        diff = {k for k in set(cfg) | set(base) if cfg.get(k) != base.get(k)}
        assert diff == {"name", *keys}, name
        assert all(cfg[k] == v for k, v in keys.items())


@pytest.mark.parametrize("override, text", [
    ("planner.regulator.n_min=512", "planner.regulator.n_min"),
    ("planner.neuron.s2=130", "planner.neuron.s2"),
    ("planner.schedule.replan_every=0", "planner.schedule.replan_every"),
    ("planner.schedule.diffusion_every_rule=-10", "planner.schedule.diffusion_every_rule"),
    ("planner.decision=fancy", "planner.decision"),
    ("model.checkpoint=/nonexistent/x.pt", "sah train model=d16"),
    ("planner=sah_nope", "unknown planner 'sah_nope'"),
])
def test_bad_config_is_one_line_and_exit_2(override, text, tmp_path, capsys):
    rc = main(["simulate", "--split", "interplan", "split.per_type=1", "split.limit=1", "planner=sah_drive",
               override, "--out", str(tmp_path / "x")])
    assert rc == 2
    err = capsys.readouterr().err
    assert text in err and err.strip().count("\n") == 0
    assert not (tmp_path / "x" / "rows").exists()  # stopped before any simulation


def test_corrupt_checkpoint_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    rc = main(["simulate", "--split", "interplan", "split.per_type=1", "split.limit=1", "planner=sah_drive",
               f"model.checkpoint={bad}", "--out", str(tmp_path / "x")])
    assert rc == 2 and "corrupt" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------ closed loop
def _closed_loop(scenario, name: str = "sah_drive", steps: int = 21, controller: str | None = None, **over):
    cfg = planner_dict(name, *[f"planner.{k}={v}" for k, v in over.items()])
    planner = build_planner(cfg, scenario)
    run, info = run_scenario(scenario, planner, build_observation("interplan"),
                             build_controller(controller or cfg["controller"]), max_steps=steps)
    return planner, run, info


@pytest.mark.parametrize("name", SAH_VARIANTS)
def test_every_variant_runs_closed_loop(small_interplan, name):
    planner, run, info = _closed_loop(small_interplan[0], name, steps=21)
    assert run.num_steps == 22 and np.isfinite(run.ego).all()
    assert planner.stats.learning_steps == len([f for f in info.frames if f["learning_step"]]) >= 3
    assert planner.stats.emergency_brakes == sum(f["emergency_brake"] for f in info.frames)
    assert all(f["label"] in (RULE, LEARNING) for f in info.frames)
    first = info.frames[0]
    assert first["rule_step"] and first["learning_step"] and first["n_proposals"] == 256
    assert info.frames[1]["replan"] is False and info.frames[1]["wall_ms"] >= 0
    if name == "sah_rule_only":
        assert set(info.modes) == {RULE}
    if name == "sah_learning_only":
        assert set(info.modes) == {LEARNING}  # forced at the first decision, which comes with the first call


def test_same_seed_same_run_other_seed_other_proposals(small_interplan):
    sc = small_interplan[4]
    _, a, ia = _closed_loop(sc, steps=11)
    _, b, ib = _closed_loop(sc, steps=11)
    d = [np.array([f["D"] for f in i.frames]) for i in (ia, ib)]
    assert np.array_equal(a.ego, b.ego) and np.array_equal(d[0], d[1], equal_nan=True)
    _, _, ic = _closed_loop(sc, steps=11, seed=7)
    assert not np.array_equal(np.array([f["D"] for f in ic.frames]), d[0], equal_nan=True)


def test_nan_proposals_are_dropped_and_fall_back_to_rule(small_interplan, monkeypatch):
    import sah_cli.planners.hybrid.learning as learning

    real = learning.propose

    def half_nan(*args, **kwargs):
        out = real(*args, **kwargs).clone()
        out[::2] = float("nan")
        return out

    monkeypatch.setattr(learning, "propose", half_nan)
    planner, run, info = _closed_loop(small_interplan[0], steps=11)
    drawn = [f["n_proposals"] for f in info.frames if f["learning_step"]]
    assert len(drawn) == 2 and planner.stats.dropped_samples == sum(drawn) // 2
    assert planner.stats.rule_fallbacks == 0
    monkeypatch.setattr(learning, "propose", lambda *a, **k: torch.full((a[3], 16, 3), float("nan"),
                                                                        dtype=torch.float64))
    planner, run, info = _closed_loop(small_interplan[0], steps=11)
    assert planner.stats.rule_fallbacks == 2 and planner.stats.dropped_samples == 256 + 256
    assert set(info.modes) == {RULE} and np.isfinite(run.ego).all()
    assert planner.stats.warnings and "no usable diffusion proposal" in planner.stats.warnings[0]


def test_two_stage_controller_tracks_a_reused_trajectory_from_now():
    """Between replans SAH-Drive returns the same trajectory object; the two-stage controller must
    follow it from the elapsed time. Tracking row 0 again keeps the speed of the plan's start."""
    from sah_cli.sim.types import Trajectory
    from sah_cli.types import EGO_STATE_DIM, StateIdx

    t = np.arange(41) * 0.1
    states = np.zeros((41, EGO_STATE_DIM))
    states[:, StateIdx.X] = 10.0 * t - 1.25 * t**2  # braking from 10 m/s at 2.5 m/s^2
    states[:, StateIdx.VX] = 10.0 - 2.5 * t
    traj = Trajectory(states, 0.1)

    def drive(same_object: bool) -> np.ndarray:
        ctrl = build_controller("two_stage")
        ego = states[0].copy()
        ctrl.reset(ego)
        for _ in range(20):
            ego = ctrl.step(ego, traj if same_object else Trajectory(states, 0.1), 0.1)
        return ego

    reused = drive(same_object=True)
    assert reused[StateIdx.VX] == pytest.approx(5.0, abs=1.0)  # the plan's speed at 2 s
    assert reused[StateIdx.X] == pytest.approx(15.0, abs=1.0)
    assert drive(same_object=False)[StateIdx.VX] > 6.5  # row 0 each step: the plan's speed never falls


def test_a_schedule_longer_than_the_trajectory_is_rejected():
    from sah_cli.planners.hybrid.config import sah_config_from_dict

    cfg = planner_dict("sah_drive", *[f"planner.schedule.{k}=50" for k in
                                      ("replan_every", "diffusion_every_rule", "diffusion_every_learning")])
    with pytest.raises(SahError, match="holds only 40 commands"):
        sah_config_from_dict(cfg)


def test_trace_is_written_to_the_simulation_log_and_read_back(small_interplan, tmp_path):
    from sah_cli.metrics import evaluate
    from sah_cli.sim.simlog import read_sim_log, write_sim_log

    sc = small_interplan[0]
    cfg = planner_dict("sah_drive")
    run, info = run_scenario(sc, build_planner(cfg, sc), build_observation("interplan"),
                             build_controller("command_replay"), max_steps=12, keep_trajectories=True)
    path = tmp_path / "run.mcap"
    write_sim_log(path, sc, run, info, planner="sah_drive", observation="interplan",
                  metrics=evaluate(sc, run, benchmark="interplan"))
    log = read_sim_log(path)
    assert len(log.frames) == len(info.frames) == 12
    for got, want in zip(log.frames, info.frames):
        assert set(got) == set(want)
        for key, value in want.items():
            if isinstance(value, float) and math.isnan(value):
                assert math.isnan(got[key])
            else:
                assert got[key] == value, key
    assert log.frames[0]["learning_step"] and log.frames[0]["n_proposals"] == 256
    assert log.proposals[0] is not None and len(log.proposals[0]) >= 15  # the 15 PDM + the best diffusion ones
