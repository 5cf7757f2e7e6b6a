"""Build a planner from its composed config (``conf/planner/<name>.yaml``) - the one place that
maps planner names to classes."""

from __future__ import annotations

import dataclasses

from sah_cli.scenario.scenario import Scenario
from sah_cli.types import SahError

#: Planners and what they are; the ones not built yet raise "not implemented yet".
#: SAH-Drive and its ablations (conf/planner/sah_*.yaml compose sah_drive.yaml).
SAH_VARIANTS = ("sah_drive", "sah_rule_only", "sah_learning_only", "sah_score_rule", "sah_scenario_rule",
                "sah_neuron_only")
#: Diffusion-ES, the faithful search budget and the measured fast one (conf/planner/diffusion_es*.yaml).
DES_VARIANTS = ("diffusion_es", "diffusion_es_fast")
PLANNERS = ("log_replay", "idm", "pdm_closed", *SAH_VARIANTS, *DES_VARIANTS)
PENDING: dict[str, str] = {}


def stores_commands(cfg: dict) -> bool:
    """Whether the planner's trajectories carry LQR commands (what ``command_replay`` plays)."""
    if cfg.get("name") == "gate":
        return cfg.get("inner") in SAH_VARIANTS + DES_VARIANTS
    return cfg.get("name") in SAH_VARIANTS + DES_VARIANTS


def default_controller(cfg: dict) -> str:
    """The controller ``controller=auto`` gives this planner: its config's ``controller`` key
    (SAH-Drive: command_replay, as SAH's scripts run it), else nuPlan's two_stage."""
    return str(cfg.get("controller") or "two_stage")


def _fields(cls, cfg: dict, planner: str) -> dict:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(cfg) - names - {"name"})
    if unknown:
        raise SahError(f"planner {planner}: unknown option(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
    return {k: v for k, v in cfg.items() if k in names}


#: Test support, accepted but not offered to users (``sah_cli.planners.gate``).
HIDDEN = ("gate",)


def check_planner(cfg: dict) -> None:
    """Raise the error :func:`build_planner` would raise for this config, without a scenario
    (so a bad planner config stops a run before any scenario is simulated)."""
    name = cfg.get("name")
    if name == "gate":
        from sah_cli.planners.gate import inner_config

        check_planner(inner_config(cfg))
        return
    if name not in PLANNERS:
        raise SahError(f"unknown planner '{name}'; valid: {', '.join(PLANNERS)}")
    if name in PENDING:
        raise SahError(f"planner {name}: not implemented yet (comes with {PENDING[name]})")
    if name == "log_replay":
        if float(cfg.get("horizon_s", 8.0)) <= 0:
            raise SahError(f"planner log_replay: horizon_s must be positive, got {cfg.get('horizon_s')}")
        return
    if name == "idm":
        from sah_cli.planners.idm import IDMPlannerConfig

        try:
            IDMPlannerConfig(**_fields(IDMPlannerConfig, cfg, name))
        except (TypeError, ValueError) as exc:
            raise SahError(f"planner idm: {exc}") from None
        return
    build_planner(cfg, None)  # the other planners do not need the scenario to be built


def build_planner(cfg: dict, scenario: Scenario | None):
    """A fresh planner for one scenario (``cfg`` is the plain dict of the planner config)."""
    name = cfg.get("name")
    if name == "gate":
        from sah_cli.planners.gate import GatePlanner, inner_config

        sid = scenario.id if scenario is not None else ""
        return GatePlanner(build_planner(inner_config(cfg), scenario), sid, cfg["gate_dir"],
                           held=sid not in set(cfg.get("free") or ()))
    if name not in PLANNERS:
        raise SahError(f"unknown planner '{name}'; valid: {', '.join(PLANNERS)}")
    if name in PENDING:
        raise SahError(f"planner {name}: not implemented yet (comes with {PENDING[name]})")
    try:
        if name == "log_replay":
            from sah_cli.planners.log_replay import LogReplayPlanner

            return LogReplayPlanner(scenario, horizon_s=float(cfg.get("horizon_s", 8.0)))
        if name == "idm":
            from sah_cli.planners.idm import IDMPlanner, IDMPlannerConfig

            return IDMPlanner(IDMPlannerConfig(**_fields(IDMPlannerConfig, cfg, name)))
        if name == "pdm_closed":
            try:
                from sah_cli.planners.pdm import build_pdm_planner
            except ImportError:
                raise SahError("planner pdm_closed: not implemented yet (comes with the PDM-Closed issue)") from None
            return build_pdm_planner(cfg)
        if name in SAH_VARIANTS:
            from sah_cli.planners.hybrid.planner import build_sah_planner

            return build_sah_planner(cfg)
        if name in DES_VARIANTS:
            from sah_cli.planners.diffusion_es.planner import build_des_planner

            return build_des_planner(cfg)
    except (TypeError, ValueError) as exc:
        raise SahError(f"planner {name}: {exc}") from None
    raise AssertionError(name)
