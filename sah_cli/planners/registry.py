"""Build a planner from its composed config (``conf/planner/<name>.yaml``) - the one place that
maps planner names to classes."""

from __future__ import annotations

import math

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


def _log_replay_horizon(cfg: dict) -> float:
    """``planner.horizon_s`` of the log-replay planner [s] (a positive number; unknown keys named)."""
    unknown = sorted(set(cfg) - {"name", "horizon_s"})
    if unknown:
        raise SahError(f"planner log_replay: unknown key(s) {', '.join(unknown)}; valid keys: horizon_s")
    value = cfg.get("horizon_s", 8.0)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
        raise SahError(f"planner.horizon_s: must be a positive number, got {value!r}")
    return float(value)


def _idm_config(cfg: dict):
    """The IDM planner's config: unknown keys and values of the wrong type (``use_speed_limit=maybe``)
    name the key; invalid values (a negative speed) say why."""
    from sah_cli.planners.idm import IDMPlannerConfig
    from sah_cli.planners.pdm.config import build_dataclass

    try:
        return build_dataclass(IDMPlannerConfig, {k: v for k, v in cfg.items() if k != "name"}, "planner")
    except (TypeError, ValueError) as exc:
        raise SahError(f"planner idm: {exc}") from None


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
        _log_replay_horizon(cfg)
        return
    if name == "idm":
        _idm_config(cfg)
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

            return LogReplayPlanner(scenario, horizon_s=_log_replay_horizon(cfg))
        if name == "idm":
            from sah_cli.planners.idm import IDMPlanner

            return IDMPlanner(_idm_config(cfg))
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
