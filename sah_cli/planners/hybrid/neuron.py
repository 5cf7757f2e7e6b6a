"""The dual-timescale decision neuron: the STDP weight update and the switching rules (pure functions).

Stage: decision of the SAH planner (``reference/sah_drive_facts.md`` 1.8-1.10, the paper's
Algorithm 1). Everything here maps a small frozen :class:`DecisionState` and one learning step's
scores to the next state, so every rule can be tested on constructed score sequences.

Labels: ``"rule"`` (the reference's "PDM") and ``"learning"`` ("Diffusion"). Scores are on the SAH
scorer's 0-100 scale: P is the best PDM proposal's, D the best diffusion proposal's, both from
the joint scoring of the learning step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from sah_cli.planners.hybrid.config import NeuronConfig, SAHDriveConfig, ScenarioRuleConfig

RULE, LEARNING = "rule", "learning"


def stdp_delta(score: float, cfg: NeuronConfig) -> float:
    """The weight change of one planner's synapse for its score (paper eq. score_STDP).

    The "time difference" is the reciprocal of the score gap, dt = 1 / (score - s1): potentiation
    A+ exp(-|dt| / tau+) above s1, depression -A- exp(-|dt| / tau-) below. A score exactly at s1
    (dt infinite) changes nothing. Examples (defaults, from w = 0.5): 100 -> +0.967, 84 -> -0.303.
    """
    gap = float(score) - cfg.s1
    if not math.isfinite(gap) or gap == 0.0:
        return 0.0
    dt = 1.0 / gap
    if dt > 0:
        return cfg.a_plus * math.exp(-abs(dt) / cfg.tau_plus)
    return -cfg.a_minus * math.exp(-abs(dt) / cfg.tau_minus)


def stdp_update(w_learning: float, w_rule: float, p: float, d: float, cfg: NeuronConfig) -> tuple[float, float]:
    """(w_r, w_c) after one learning step: w_c moves with the PDM score P, w_r with the diffusion
    score D; both clipped to [0, 1]."""
    w_rule = min(max(w_rule + stdp_delta(p, cfg), 0.0), 1.0)
    w_learning = min(max(w_learning + stdp_delta(d, cfg), 0.0), 1.0)
    return w_learning, w_rule


@dataclass(frozen=True)
class DecisionState:
    """What the decision keeps across frames.

    Attributes:
        label: the planner whose trajectory is output (``"rule"`` or ``"learning"``).
        diffusion_every: the current learning-step period [iterations].
        w_learning, w_rule: the synaptic weights w_r, w_c.
        trapped_count: consecutive learning steps with both best scores below ``trapped_score``.
        trapped: ``trapped_count`` reached ``n_p`` (cleared as soon as one score is not below).
        excellent_count: consecutive learning steps with P above ``excellent_score``.
    """

    label: str = RULE
    diffusion_every: int = 10
    w_learning: float = 0.5
    w_rule: float = 0.5
    trapped_count: int = 0
    trapped: bool = False
    excellent_count: int = 0

    @staticmethod
    def initial(cfg: SAHDriveConfig) -> DecisionState:
        return DecisionState(label=RULE, diffusion_every=cfg.schedule.diffusion_every_rule,
                             w_learning=cfg.neuron.w_learning, w_rule=cfg.neuron.w_rule)


def update_trapped(state: DecisionState, p: float, d: float, cfg: ScenarioRuleConfig) -> DecisionState:
    """Count a learning step with both best scores below ``trapped_score``; any other resets."""
    if p < cfg.trapped_score and d < cfg.trapped_score:
        count = state.trapped_count + 1
        return replace(state, trapped_count=count, trapped=state.trapped or count >= cfg.n_p)
    return replace(state, trapped_count=0, trapped=False)


def _to_learning(state: DecisionState, d: float, cfg: SAHDriveConfig, keep_confident: bool) -> DecisionState:
    every = cfg.schedule.diffusion_every_learning
    if keep_confident and d > cfg.schedule.confident_score:
        every = cfg.schedule.diffusion_every_rule
    return replace(state, label=LEARNING, diffusion_every=every, excellent_count=0)


def _to_rule(state: DecisionState, cfg: SAHDriveConfig) -> DecisionState:
    return replace(state, label=RULE, diffusion_every=cfg.schedule.diffusion_every_rule)


def decide_full(state: DecisionState, p: float, d: float, agents_ahead: int, red_light: bool,
                cfg: SAHDriveConfig) -> DecisionState:
    """The full dual-timescale decision, in the reference's order (1.9 c); the later rule overrides,
    and when neither fires the label and period stay (hysteresis)."""
    nc, sc = cfg.neuron, cfg.scenario
    s2 = nc.s2
    w_r, w_c = state.w_learning, state.w_rule
    neuron_learning = w_r > w_c or (w_r < nc.tie_low and w_c < nc.tie_low)
    if ((neuron_learning and p > s2 and d > s2) or p < s2) and agents_ahead <= sc.max_agents_ahead \
            or state.trapped:
        state = _to_learning(state, d, cfg, keep_confident=True)
    neuron_rule = w_c > w_r or (w_r > nc.tie_high and w_c > nc.tie_high)
    if (neuron_rule and p > s2 and d > s2) or (d < s2 and p > s2) or state.excellent_count >= sc.n_e or red_light:
        state = _to_rule(state, cfg)
        if p < s2:  # the counter or the red light fired while PDM itself is poor
            state = replace(state, label=LEARNING, diffusion_every=cfg.schedule.diffusion_every_learning,
                            excellent_count=0)
    return state


def decide_score_rule(state: DecisionState, p: float, d: float, cfg: SAHDriveConfig) -> DecisionState:
    """Score rule only (ablation 1): PDM poor -> learning; diffusion poor and PDM not -> rule."""
    s2 = cfg.neuron.s2
    if p < s2:
        return _to_learning(state, d, cfg, keep_confident=False)
    if d < s2 and p > s2:
        return _to_rule(state, cfg)
    return state


def decide_neuron_only(state: DecisionState, cfg: SAHDriveConfig) -> DecisionState:
    """STDP neuron only (ablation 2): the larger weight wins; a tie keeps the label."""
    if state.w_learning > state.w_rule:
        return _to_learning(state, 0.0, cfg, keep_confident=False)
    if state.w_rule > state.w_learning:
        return _to_rule(state, cfg)
    return state


def decide_scenario_rule(state: DecisionState, red_light: bool, cfg: SAHDriveConfig) -> DecisionState:
    """Scenario rule only (ablation 3): trapped -> learning; excellent PDM or a red light -> rule."""
    if state.trapped:
        state = _to_learning(state, 0.0, cfg, keep_confident=False)
    if state.excellent_count >= cfg.scenario.n_e or red_light:
        state = _to_rule(state, cfg)
    return state


def learning_step_decision(state: DecisionState, p: float, d: float, agents_ahead: int, red_light: bool,
                           cfg: SAHDriveConfig) -> DecisionState:
    """Everything the decision does at one learning step, in the reference's order: the trapped
    counter, the STDP weights, the mode's rule (``cfg.decision``), the forced label of the planner
    ablations (``cfg.force``), then the excellent-PDM counter (after the decision)."""
    state = update_trapped(state, p, d, cfg.scenario)
    w_r, w_c = stdp_update(state.w_learning, state.w_rule, p, d, cfg.neuron)
    state = replace(state, w_learning=w_r, w_rule=w_c)
    if cfg.decision == "full":
        state = decide_full(state, p, d, agents_ahead, red_light, cfg)
    elif cfg.decision == "score_rule":
        state = decide_score_rule(state, p, d, cfg)
    elif cfg.decision == "neuron_only":
        state = decide_neuron_only(state, cfg)
    elif cfg.decision == "scenario_rule":
        state = decide_scenario_rule(state, red_light, cfg)
    else:  # pragma: no cover - the config validates the mode
        raise ValueError(cfg.decision)
    if cfg.force == "learning":
        state = replace(state, label=LEARNING, diffusion_every=cfg.schedule.diffusion_every_learning,
                        excellent_count=0)
    elif cfg.force == "rule":
        state = _to_rule(state, cfg)
    excellent = state.excellent_count + 1 if p > cfg.scenario.excellent_score else 0
    return replace(state, excellent_count=excellent)
