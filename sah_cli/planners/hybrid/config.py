"""SAH-Drive's configuration: every constant of the hybrid as a frozen dataclass, with its paper name.

Filled from the plain dict of ``conf/planner/sah_drive.yaml`` (and the ablation configs that
compose it) by :func:`sah_config_from_dict`; unknown keys, wrong types and out-of-range values raise
:class:`~sah_cli.types.SahError` naming the key. Defaults are the reference code's
(``reference/sah_drive_facts.md`` 1.1, 1.2); the thresholds the reference hard-codes are keys here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

from sah_cli.planners.pdm.config import PDMClosedConfig, SAHScorerConfig, build_dataclass, planner_config_from_dict
from sah_cli.types import SahError

#: Decision modes (``ablation_dual_timescale`` 0 / 1 / 2 / 3 of the reference, 1.10).
DECISIONS = ("full", "score_rule", "neuron_only", "scenario_rule")
#: Forced labels (``ablation_planner`` 0 / 2 / 1).
FORCES = ("none", "rule", "learning")


def _check(ok: bool, where: str, msg: str) -> None:
    if not ok:
        raise SahError(f"{where}: {msg}")


def _score(value: float, where: str) -> None:
    _check(0.0 <= value <= 100.0, where, f"must be a score between 0 and 100, got {value}")


@dataclass(frozen=True)
class ScheduleConfig:
    """When each step runs, in simulation iterations of 0.1 s (1.9)."""

    replan_every: int = 5  # replan_freq: between replans the previous trajectory is returned unchanged
    diffusion_every_rule: int = 10  # diffusion_freq_low: learning step period while the label is "rule"
    diffusion_every_learning: int = 5  # diffusion_freq_high: ... while the label is "learning"
    confident_score: float = 95.0  # D above this keeps diffusion_every_rule in the "learning" label

    def validate(self, where: str) -> None:
        for name in ("replan_every", "diffusion_every_rule", "diffusion_every_learning"):
            _check(getattr(self, name) >= 1, f"{where}.{name}", f"must be a positive number of steps, "
                   f"got {getattr(self, name)}")
            _check(getattr(self, name) % self.replan_every == 0 or name == "replan_every", f"{where}.{name}",
                   f"must be a multiple of replan_every ({self.replan_every}), got {getattr(self, name)}")
        _score(self.confident_score, f"{where}.confident_score")


@dataclass(frozen=True)
class RegulatorConfig:
    """The proposal-number regulator (1.6): N halves above tau, doubles below, within [N_min, N_max]."""

    n_init: int = 256  # N at the first learning step
    n_min: int = 32  # N_min
    n_max: int = 256  # N_max
    tau: float = 98.0  # tau: the best diffusion score that halves N

    def validate(self, where: str) -> None:
        _check(self.n_min >= 1, f"{where}.n_min", f"must be >= 1, got {self.n_min}")
        _check(self.n_min <= self.n_max, f"{where}.n_min", f"N_min {self.n_min} exceeds n_max {self.n_max}")
        _check(self.n_min <= self.n_init <= self.n_max, f"{where}.n_init",
               f"must be within [n_min, n_max] = [{self.n_min}, {self.n_max}], got {self.n_init}")
        _score(self.tau, f"{where}.tau")


@dataclass(frozen=True)
class FusionConfig:
    """The trajectory fusion (paper eq. p_fused, 1.7)."""

    alpha: float = 5.0  # alpha, on the 0-100 score scale

    def validate(self, where: str) -> None:
        _check(self.alpha >= 0, f"{where}.alpha", f"must be >= 0, got {self.alpha}")


@dataclass(frozen=True)
class NeuronConfig:
    """The score rule and the STDP neuron (1.8, paper eq. score_STDP)."""

    s1: float = 85.0  # s1, "excellent": the STDP reference score (s_post)
    s2: float = 73.0  # s2, "poor"
    a_plus: float = 1.0  # A+
    a_minus: float = 0.5  # A-
    tau_plus: float = 2.0  # tau+
    tau_minus: float = 2.0  # tau-
    w_learning: float = 0.5  # w_r at the start of a scenario
    w_rule: float = 0.5  # w_c at the start of a scenario
    tie_low: float = 0.01  # both weights below: the neuron counts as preferring learning
    tie_high: float = 0.99  # both weights above: ... rule

    def validate(self, where: str) -> None:
        _score(self.s1, f"{where}.s1")
        _score(self.s2, f"{where}.s2")
        for name in ("a_plus", "a_minus"):
            _check(getattr(self, name) >= 0, f"{where}.{name}", f"must be >= 0, got {getattr(self, name)}")
        for name in ("tau_plus", "tau_minus"):
            _check(getattr(self, name) > 0, f"{where}.{name}", f"must be > 0, got {getattr(self, name)}")
        for name in ("w_learning", "w_rule", "tie_low", "tie_high"):
            _check(0.0 <= getattr(self, name) <= 1.0, f"{where}.{name}",
                   f"must be within [0, 1], got {getattr(self, name)}")


@dataclass(frozen=True)
class ScenarioRuleConfig:
    """The scenario-based rule (1.9 c): trapped, excellent PDM, red light, agents ahead."""

    trapped_score: float = 80.0  # both best scores below this count towards "trapped"
    n_p: int = 5  # n_p: consecutive learning steps below trapped_score
    excellent_score: float = 93.0  # the best PDM score above this counts towards "excellent"
    n_e: int = 6  # n_e: consecutive learning steps above excellent_score
    max_agents_ahead: int = 3  # more agents in the corridors ahead block the switch to learning

    def validate(self, where: str) -> None:
        _score(self.trapped_score, f"{where}.trapped_score")
        _score(self.excellent_score, f"{where}.excellent_score")
        _check(self.n_p >= 1, f"{where}.n_p", f"must be >= 1, got {self.n_p}")
        _check(self.n_e >= 1, f"{where}.n_e", f"must be >= 1, got {self.n_e}")
        _check(self.max_agents_ahead >= 0, f"{where}.max_agents_ahead", f"must be >= 0, got {self.max_agents_ahead}")


@dataclass(frozen=True)
class ModelSection:
    """The diffusion proposal model the learning branch samples (``conf/model/*.yaml``)."""

    name: str = "d16"
    checkpoint: str | None = "builtin:d16_mini.pt"
    sample_steps: int | None = None  # DDIM steps (None: the checkpoint's)
    eta: float | None = None  # DDIM stochasticity (None: the checkpoint's)
    # the architecture keys of conf/model (checked against the checkpoint when given)
    feature_dim: int | None = None
    num_layers: int | None = None
    num_heads: int | None = None
    ffn_dim: int | None = None
    T: int | None = None
    extra: dict = field(default_factory=dict)  # other keys of the model group (training only)

    def validate(self, where: str) -> None:
        _check(self.sample_steps is None or self.sample_steps >= 1, f"{where}.sample_steps",
               f"must be >= 1, got {self.sample_steps}")
        _check(self.eta is None or self.eta >= 0, f"{where}.eta", f"must be >= 0, got {self.eta}")

    def expected(self) -> dict:
        """The architecture fields a loaded checkpoint must match."""
        keys = ("feature_dim", "num_layers", "num_heads", "ffn_dim", "T")
        return {k: getattr(self, k) for k in keys if getattr(self, k) is not None}


@dataclass(frozen=True)
class SAHDriveConfig:
    """Everything :class:`~sah_cli.planners.hybrid.planner.SAHDrivePlanner` needs."""

    name: str = "sah_drive"
    seed: int = 0  # seeds the diffusion sampling once per scenario (the reference's SEED)
    rule: PDMClosedConfig = field(default_factory=PDMClosedConfig)  # the PDM-Closed branch (SAH scorer, 4 s)
    model: ModelSection = field(default_factory=ModelSection)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    regulator: RegulatorConfig = field(default_factory=RegulatorConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    neuron: NeuronConfig = field(default_factory=NeuronConfig)
    scenario: ScenarioRuleConfig = field(default_factory=ScenarioRuleConfig)
    decision: Literal["full", "score_rule", "neuron_only", "scenario_rule"] = "full"
    force: Literal["none", "rule", "learning"] = "none"
    emergency_brake: bool = True  # false: the reference, which computes PDM's brake and discards it
    controller: str = "command_replay"  # the controller `controller=auto` picks (SAH's one-stage controller)

    def validate(self, where: str = "planner") -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if hasattr(value, "validate") and f.name != "rule":
                value.validate(f"{where}.{f.name}")
        _check(isinstance(self.rule.scorer, SAHScorerConfig), f"{where}.rule.scorer",
               "SAH-Drive's thresholds live on the SAH scorer's 0-100 scale: use scorer sah")
        _check(self.rule.proposals.proposal_steps <= self.rule.proposals.output_steps, f"{where}.rule.proposals",
               "proposal_steps must not exceed output_steps")
        longest = max(self.schedule.diffusion_every_rule, self.schedule.diffusion_every_learning,
                      self.schedule.replan_every)
        _check(longest <= self.rule.proposals.proposal_steps, f"{where}.schedule",
               f"a trajectory is reused for up to {longest} steps but holds only "
               f"{self.rule.proposals.proposal_steps} commands (rule.proposals.proposal_steps)")


_MODEL_KEYS = {f.name for f in fields(ModelSection)} - {"extra"}


def sah_config_from_dict(data: Mapping[str, Any], where: str = "planner") -> SAHDriveConfig:
    """The config of the composed ``conf/planner/sah_drive.yaml`` dict (or an ablation config)."""
    _check(isinstance(data, Mapping), where, f"must be a mapping, got {type(data).__name__}")
    data = dict(data)
    rule = planner_config_from_dict(dict(data.pop("rule", None) or {}), f"{where}.rule")
    model = dict(data.pop("model", None) or {})
    model_known = {k: v for k, v in model.items() if k in _MODEL_KEYS}
    model_cfg = build_dataclass(ModelSection, model_known, f"{where}.model")
    model_cfg = replace(model_cfg, extra={k: v for k, v in model.items() if k not in _MODEL_KEYS})
    cfg = build_dataclass(SAHDriveConfig, data, where)
    cfg = replace(cfg, rule=rule, model=model_cfg)
    cfg.validate(where)
    return cfg
