"""SAH-Drive (Fan et al., ICML 2025): the scenario-aware hybrid of PDM-Closed and a diffusion model.

Per call (``reference/sah_drive_facts.md`` 1.9; the schedule in :mod:`.schedule`):

1. Not a replan frame (every ``replan_every`` = 5 iterations): return the previous trajectory
   object unchanged (the command-replay controller then plays its next stored command).
2. Rule step (while the label is "rule", and with every learning step): PDM-Closed's 15
   proposals, simulated over 4 s and scored by the SAH scorer; the best becomes the rule
   trajectory (its simulated states and LQR commands). The agents ahead in the proposal corridors
   and whether a red light is the nearest object ahead are kept for the decision.
3. Learning step (every ``diffusion_every`` iterations: 10 while "rule", 5 while "learning"): N
   diffusion proposals scored jointly with the 15 (:mod:`.learning`), the regulator's N for the
   next step (:mod:`.regulator`), the fused trajectory of the best PDM and the best diffusion
   proposal (:mod:`.fusion`), the decision (:mod:`.neuron`).
4. Output: the rule trajectory while the label is "rule", the fused one while it is "learning".

Fixes of the reference's plain bugs (``docs/fidelity.md``): the emergency brake that PDM-Closed
computes is applied to the rule trajectory (``emergency_brake: false`` discards it, as the
reference does); headings are interpolated unwrapped and blended through sin/cos.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from sah_cli.planners.hybrid.config import SAHDriveConfig
from sah_cli.planners.hybrid.fusion import fuse_poses, fusion_weights
from sah_cli.planners.hybrid.learning import LearningStep, joint_step, load_model, sample_world_proposals
from sah_cli.planners.hybrid.neuron import LEARNING, RULE, DecisionState, learning_step_decision
from sah_cli.planners.hybrid.regulator import next_num_proposals
from sah_cli.planners.hybrid.schedule import steps_at
from sah_cli.planners.pdm.emergency import brake_trajectory, needs_emergency_brake
from sah_cli.planners.pdm.planner import PDMClosedPlanner, RuleStep
from sah_cli.sim.lqr import simulate_proposals_with_commands
from sah_cli.sim.types import PlannerInitialization, PlannerInput, Trajectory
from sah_cli.types import SahError, StateIdx

S = StateIdx
log = logging.getLogger("sah.planner.sah_drive")
#: Diffusion proposals kept on a trajectory for logs and renders (the best ones).
LOGGED_PROPOSALS = 16


@dataclass
class PlannerStats:
    """Counters over one scenario (they become result columns)."""

    learning_steps: int = 0
    dropped_samples: int = 0  # non-finite diffusion samples removed before scoring
    rule_fallbacks: int = 0  # learning steps left without any usable diffusion proposal
    emergency_brakes: int = 0
    warnings: list[str] = field(default_factory=list)


class SAHDrivePlanner:
    """SAH-Drive implementing the :class:`~sah_cli.sim.types.Planner` protocol (module docstring)."""

    def __init__(self, cfg: SAHDriveConfig) -> None:
        self.cfg = cfg
        self.name = cfg.name
        self.rule = PDMClosedPlanner(cfg.rule)
        self.model, self.meta = load_model(cfg.model)
        self._reset()

    def _reset(self) -> None:
        cfg = self.cfg
        self.state = DecisionState.initial(cfg)
        self.n = cfg.regulator.n_init
        self.generator = torch.Generator().manual_seed(int(cfg.seed))
        self.stats = PlannerStats()
        self._last: Trajectory | None = None
        self._rule_traj: Trajectory | None = None
        self._fused: Trajectory | None = None
        self._record: dict = {}

    # ------------------------------------------------------------------------------------ protocol
    def initialize(self, init: PlannerInitialization) -> None:
        self.rule.initialize(init)
        self._dt = float(init.dt)
        self._reset()

    def frame_record(self) -> dict:
        """What the last call did (the per-frame trace; the loop adds the wall time)."""
        return self._record

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        cfg, st = self.cfg, self.state
        steps = steps_at(inp.iteration, st.label, st.diffusion_every, cfg.schedule)
        rec = {"iteration": inp.iteration, "replan": steps.replan, "rule_step": False, "learning_step": False,
               "P": math.nan, "D": math.nan, "n_proposals": 0, "fusion_w_learning": math.nan,
               "agents_ahead": -1, "red_light": False, "dropped": 0, "emergency_brake": False}
        if not steps.rule and self._last is not None:  # not a replan, or "learning" between learning steps
            self._record = self._finish(rec)
            return self._last
        ego = np.asarray(inp.ego_state, dtype=np.float64)
        rule_step = self.rule.propose(inp)
        rec["rule_step"] = True
        if rule_step is None:  # no lane to follow: brake where we are
            self._rule_traj = self._brake(ego, {"no_route": True})
            self._last = self._rule_traj
            self._record = self._finish(rec)
            return self._last
        rec["agents_ahead"] = int(rule_step.rollout.agents_ahead)
        rec["red_light"] = bool(rule_step.rollout.red_light_ahead)
        self._rule_traj = self._rule_trajectory(ego, rule_step, rec)
        fallback = False
        if steps.learning:
            fallback = not self._learning_step(inp, ego, rule_step, rec)
        label = self.state.label
        out = self._fused if label == LEARNING and self._fused is not None and not fallback else self._rule_traj
        self._last = out
        self._record = self._finish(rec)
        return out

    # ------------------------------------------------------------------------------------ steps
    def _finish(self, rec: dict) -> dict:
        st = self.state
        rec.update(label=self._last.mode if self._last is not None else st.label, decision_label=st.label,
                   w_learning=st.w_learning, w_rule=st.w_rule, trapped_count=st.trapped_count, trapped=st.trapped,
                   excellent_count=st.excellent_count, diffusion_every=st.diffusion_every, next_n=self.n)
        return rec

    def _trajectory(self, states: np.ndarray, commands: np.ndarray, mode: str, proposals: np.ndarray | None,
                    info: dict) -> Trajectory:
        return Trajectory(states, self._dt, commands=commands, mode=mode, proposals=proposals, info=info)

    def _brake(self, ego: np.ndarray, info: dict) -> Trajectory:
        """PDM's emergency-brake line, tracked by the LQR so that it carries commands."""
        n = self.cfg.rule.proposals.proposal_steps
        poses = brake_trajectory(ego, n, self._dt, self.cfg.rule.emergency_brake, self.rule.params)[:, :3]
        states, commands = simulate_proposals_with_commands(ego, poses[None], self._dt)
        return self._trajectory(states[0], commands[0], RULE, None, {"emergency_brake": True, **info})

    def _rule_trajectory(self, ego: np.ndarray, step: RuleStep, rec: dict) -> Trajectory:
        """The best of the 15 (PDM-only scoring): its simulated states and commands, or the brake."""
        best = step.best
        speed = float(np.hypot(ego[S.VX], ego[S.VY]))
        ttc = float(step.scores.collision_step[best]) * self._dt if step.scores.collision_step is not None \
            else math.inf
        if self.cfg.emergency_brake and needs_emergency_brake(ttc, speed, self.cfg.rule.emergency_brake):
            self.stats.emergency_brakes += 1
            rec["emergency_brake"] = True
            return self._brake(ego, {"best": best})
        info = {"best": best, "best_score": float(step.scores.scores[best]), "speed_limit": step.speed_limit}
        return self._trajectory(step.states[best], step.commands[best], RULE, step.proposals[:, :, :3], info)

    def _learning_step(self, inp: PlannerInput, ego: np.ndarray, rule_step: RuleStep, rec: dict) -> bool:
        """Sample, score jointly, regulate, fuse, decide. False when no diffusion proposal was usable
        (the decision is then left as it was and this frame outputs the rule trajectory)."""
        cfg = self.cfg
        n = self.n
        horizon = rule_step.proposals.shape[1]
        poses, dropped = sample_world_proposals(self.model, self.meta, inp.ego_history, n, horizon, self._dt,
                                                self.generator, cfg.model.sample_steps, cfg.model.eta)
        step = joint_step(rule_step, self.rule.scorer, ego, poses, dropped, n, self._dt)
        self.stats.learning_steps += 1
        self.stats.dropped_samples += step.dropped
        rec.update(learning_step=True, n_proposals=n, dropped=step.dropped, P=step.p)
        best_d = step.best_learning
        if best_d is None or not math.isfinite(step.d) or not math.isfinite(step.p):
            self.stats.rule_fallbacks += 1
            msg = (f"iteration {inp.iteration}: no usable diffusion proposal ({step.dropped} of {n} not finite); "
                   "the rule trajectory is used")
            if len(self.stats.warnings) < 10:
                self.stats.warnings.append(msg)
            log.warning(msg)
            return False
        p, d = step.p, step.d
        rec["D"] = d
        self.n = next_num_proposals(n, d, cfg.regulator)
        fused = self._fuse(ego, rule_step, step, p, d, rec)
        self.state = learning_step_decision(self.state, p, d, int(rule_step.rollout.agents_ahead),
                                            bool(rule_step.rollout.red_light_ahead), cfg)
        if fused is None:
            self.stats.rule_fallbacks += 1
            return False
        self._fused = fused
        return True

    def _fuse(self, ego: np.ndarray, rule_step: RuleStep, step: LearningStep, p: float, d: float,
              rec: dict) -> Trajectory | None:
        """The fused trajectory (not re-scored, as in the reference), or None if it is not finite."""
        w_rule, w_learning = fusion_weights(p, d, self.cfg.fusion.alpha)
        rec["fusion_w_learning"] = w_learning
        fused = fuse_poses(rule_step.proposals[step.best_rule, :, :3], step.proposals[step.best_learning], w_rule)
        states, commands = simulate_proposals_with_commands(ego, fused[None], self._dt)
        if not (np.isfinite(states).all() and np.isfinite(commands).all()):
            return None
        order = np.argsort(-step.scores[step.num_rule:], kind="stable")[:LOGGED_PROPOSALS]
        shown = np.concatenate([rule_step.proposals[:, :, :3], step.proposals[order]], axis=0)
        info = {"P": p, "D": d, "w_learning": w_learning, "n_proposals": step.requested}
        return self._trajectory(states[0], commands[0], LEARNING, shown, info)


def build_sah_planner(cfg: dict) -> SAHDrivePlanner:
    """SAH-Drive from the dict of ``conf/planner/sah_drive.yaml`` (or an ablation config).

    Raises:
        SahError: a bad key or value (the message names it), a missing or corrupt checkpoint.
    """
    from sah_cli.planners.hybrid.config import sah_config_from_dict

    if not isinstance(cfg, dict):
        raise SahError(f"planner sah_drive: config must be a mapping, got {type(cfg).__name__}")
    return SAHDrivePlanner(sah_config_from_dict(cfg, "planner"))
