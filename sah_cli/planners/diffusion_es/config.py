"""Diffusion-ES's configuration: the search, the schedule and the scorer as frozen dataclasses.

Filled from the plain dict of ``conf/planner/diffusion_es.yaml`` (or ``diffusion_es_fast.yaml``)
by :func:`des_config_from_dict`; unknown keys, wrong types and out-of-range values raise
:class:`~sah_cli.types.SahError` naming the key. Defaults are Diffusion-ES's
(``reference/diffusion_facts.md`` 1.6-1.8).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

from sah_cli.planners.hybrid.config import ModelSection
from sah_cli.planners.pdm.config import (PDMClosedConfig, SAHScorerConfig, build_dataclass, planner_config_from_dict,
                                         scorer_config_from_dict, scorer_file)
from sah_cli.types import SahError

#: The scorer kind of ``conf/scorer/diffusion_es.yaml``: SAH's metric set, aggregated like PDM.
SCORER_KIND = "diffusion_es"


def _check(ok: bool, where: str, msg: str) -> None:
    if not ok:
        raise SahError(f"{where}: {msg}")


@dataclass(frozen=True)
class SearchConfig:
    """The evolutionary search (diffusion_facts.md 1.6)."""

    population: int = 128  # samples per generation (the planner's predictions_per_sample)
    iterations: int = 20  # generations after the initial one (cem_iters)
    temperature: float = 0.1  # selection probability ~ exp(temperature x score), score on 0-100
    mutation_k_start: int = 5  # k = int(linspace(k_start, k_end, iterations)) truncated DDIM steps ...
    mutation_k_end: int = 1  # ... of the mutation at each iteration
    mutation_stride: int = 1  # training timesteps per mutation step (1: the tail t = k - 1 .. 0, as Diffusion-ES)
    initial_steps: int = 100  # DDIM steps of the initial population (Diffusion-ES: all 100)
    eta: float = 0.0  # DDIM stochasticity of every denoising step
    warm_start: bool = True  # the last P members of the initial population are PDM-Closed's P proposals

    def validate(self, where: str) -> None:
        _check(self.population >= 1, f"{where}.population", f"must be >= 1, got {self.population}")
        _check(self.iterations >= 0, f"{where}.iterations", f"must be >= 0, got {self.iterations}")
        _check(self.temperature >= 0, f"{where}.temperature", f"must be >= 0, got {self.temperature}")
        for name in ("mutation_k_start", "mutation_k_end", "mutation_stride", "initial_steps"):
            _check(getattr(self, name) >= 1, f"{where}.{name}", f"must be >= 1, got {getattr(self, name)}")
        _check(self.eta >= 0, f"{where}.eta", f"must be >= 0, got {self.eta}")


@dataclass(frozen=True)
class DiffusionESConfig:
    """Everything :class:`~sah_cli.planners.diffusion_es.planner.DiffusionESPlanner` needs."""

    name: str = "diffusion_es"
    seed: int = 0  # seeds all sampling once per scenario
    rule: PDMClosedConfig = field(default_factory=PDMClosedConfig)  # the warm-start proposals and scoring context
    model: ModelSection = field(default_factory=ModelSection)
    scorer: SAHScorerConfig = field(default_factory=SAHScorerConfig)  # Diffusion-ES's weights (conf/scorer)
    search: SearchConfig = field(default_factory=SearchConfig)
    replan_every: int = 5  # [iterations of 0.1 s] between replans the last trajectory is returned
    controller: str = "command_replay"  # what controller=auto picks (Diffusion-ES's one-stage controller)

    @property
    def num_rule_proposals(self) -> int:
        return len(self.rule.idm.speed_limit_fractions) * (1 + len(self.rule.proposals.lateral_offsets))

    def validate(self, where: str = "planner") -> None:
        self.search.validate(f"{where}.search")
        self.model.validate(f"{where}.model")
        _check(self.replan_every >= 1, f"{where}.replan_every", f"must be >= 1, got {self.replan_every}")
        _check(self.replan_every <= self.rule.proposals.proposal_steps, f"{where}.replan_every",
               f"a trajectory is reused for {self.replan_every} steps but holds only "
               f"{self.rule.proposals.proposal_steps} commands (rule.proposals.proposal_steps)")
        horizon = self.rule.proposals.output_steps * self.rule.proposals.dt
        _check(horizon >= 8.0 - 1e-9, f"{where}.rule.proposals.output_steps",
               f"the warm start resamples PDM's proposals to the model's 8 s, got {horizon:g} s")
        s = self.search
        _check(s.mutation_k_start * s.mutation_stride <= (self.model.T or 100), f"{where}.search",
               "mutation_k_start x mutation_stride must not exceed the model's T")
        _check(not s.warm_start or s.population > self.num_rule_proposals, f"{where}.search.population",
               f"the warm start replaces {self.num_rule_proposals} members: population must exceed that, "
               f"got {s.population}")


def des_scorer_config(data: Mapping | str | None, where: str = "scorer") -> SAHScorerConfig:
    """The metric settings of a ``kind: diffusion_es`` scorer config (``conf/scorer/diffusion_es.yaml``,
    or its name). Its keys are the SAH scorer's; only the aggregation differs (:mod:`.scorer`)."""
    if isinstance(data, str):
        data = scorer_file(data)
    _check(isinstance(data, Mapping), where, f"must be a scorer name or a mapping, got {data!r}")
    data = dict(data)
    _check(data.get("kind") == SCORER_KIND, f"{where}.kind", f"Diffusion-ES needs kind {SCORER_KIND}, "
           f"got {data.get('kind')!r}")
    cfg = scorer_config_from_dict({**data, "kind": "sah"}, where)
    assert isinstance(cfg, SAHScorerConfig)
    return cfg


_MODEL_KEYS = {f.name for f in fields(ModelSection)} - {"extra"}


def des_config_from_dict(data: Mapping[str, Any], where: str = "planner") -> DiffusionESConfig:
    """The config of the composed ``conf/planner/diffusion_es*.yaml`` dict.

    ``rule.scorer`` is replaced by the Diffusion-ES scorer's metric settings, so the rule step's
    context and the search are scored alike.
    """
    _check(isinstance(data, Mapping), where, f"must be a mapping, got {type(data).__name__}")
    data = dict(data)
    scorer = des_scorer_config(data.pop("scorer", SCORER_KIND), f"{where}.scorer")
    rule_data = dict(data.pop("rule", None) or {})
    rule_data["scorer"] = {k: getattr(scorer, k) for k in (f.name for f in fields(scorer))}
    rule_data["scorer"]["comfort"] = {f.name: getattr(scorer.comfort, f.name) for f in fields(scorer.comfort)}
    rule_data["scorer"]["ttc_offsets"] = list(scorer.ttc_offsets)
    rule = planner_config_from_dict(rule_data, f"{where}.rule")
    model = dict(data.pop("model", None) or {})
    model_cfg = build_dataclass(ModelSection, {k: v for k, v in model.items() if k in _MODEL_KEYS}, f"{where}.model")
    model_cfg = replace(model_cfg, extra={k: v for k, v in model.items() if k not in _MODEL_KEYS})
    cfg = build_dataclass(DiffusionESConfig, data, where)
    cfg = replace(cfg, rule=rule, model=model_cfg, scorer=scorer)
    cfg.validate(where)
    return cfg
