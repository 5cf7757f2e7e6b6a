"""Diffusion-ES (Yang et al., CVPR 2024): evolutionary search over a diffusion model's samples.

Per replanning call (every ``replan_every`` = 5 iterations, ``reference/diffusion_facts.md`` 1.6-1.8;
in between the previous trajectory is returned unchanged):

1. PDM-Closed's P = 15 proposals (IDM at 5 target speeds x 3 paths), simulated and with the
   scoring context of this call (forecast, drivable area, centerline).
2. Initial population: ``population`` samples of the diffusion model (``initial_steps`` DDIM
   steps from noise), in its standardised Verlet-action space. Warm start: the last P members are
   replaced by the P proposals, taken in the ego frame at 0.5 .. 8 s and converted to actions.
3. Every member is decoded to poses (16 at 0.5 s, ego frame), resampled to 0.1 s with the heading
   unwrapped and moved to the world frame at the rear axle (``sampler.local_to_global``), cut to
   the scored 4 s, tracked by the batched LQR + bicycle and scored by the Diffusion-ES scorer
   (:mod:`.scorer`); non-finite members score -inf (never selected).
4. ``iterations`` generations of :func:`.search.evolve`: softmax selection, truncated
   renoise-denoise mutation with k = linspace(5, 1, iterations) steps, re-scoring.
5. Final choice: the last generation together with the P original PDM proposals, scored jointly
   (:func:`~sah_cli.planners.hybrid.learning.joint_step`); the argmax wins, so the planner can
   always fall back to a PDM proposal. Output: its simulated 4 s states and LQR commands (played by
   ``command_replay``, Diffusion-ES's one-stage controller). Mode "learning" when a diffusion
   member wins, "rule" when a PDM proposal does.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import torch

from sah_cli.geometry import to_local
from sah_cli.planners.diffusion.features import history_features, prev2_poses
from sah_cli.planners.diffusion.sampler import (FUTURE_DT_S, finite_mask, from_actions, local_to_global,
                                                renoise_denoise, sample_actions, to_actions)
from sah_cli.planners.diffusion_es.config import DiffusionESConfig
from sah_cli.planners.diffusion_es.scorer import DiffusionESScorer
from sah_cli.planners.diffusion_es.search import SearchResult, evolve, mutation_schedule
from sah_cli.planners.hybrid.learning import joint_step, load_model
from sah_cli.planners.hybrid.planner import PlannerStats
from sah_cli.planners.pdm.emergency import brake_trajectory
from sah_cli.planners.pdm.planner import PDMClosedPlanner, RuleStep
from sah_cli.sim.lqr import simulate_proposals_with_commands
from sah_cli.sim.types import PlannerInitialization, PlannerInput, Trajectory
from sah_cli.types import SahError

log = logging.getLogger("sah.planner.diffusion_es")
LEARNING, RULE = "learning", "rule"
#: Diffusion members kept on a trajectory for logs and renders (the best ones).
LOGGED_PROPOSALS = 16


def pdm_proposal_actions(rule_poses: np.ndarray, ego_pose: np.ndarray, prev2: torch.Tensor, scale: torch.Tensor,
                         dt: float) -> torch.Tensor:
    """PDM proposals as members of the population: ``[P, 16, 3]`` standardised Verlet actions.

    Args:
        rule_poses: ``[P, K, 3]`` world-frame IDM poses every ``dt`` from now (K - 1 >= 8 s / dt).
        ego_pose: the rear axle (x, y, yaw) now; prev2: ``[2, 3]`` the Verlet anchor (-0.5 s, 0 s).
    """
    stride = round(FUTURE_DT_S / dt)
    future = rule_poses[:, stride::stride][:, :16, :3]
    if future.shape[1] != 16:
        raise ValueError(f"PDM proposals cover {(rule_poses.shape[1] - 1) * dt:g} s, the warm start needs 8 s")
    local = to_local(future, np.asarray(ego_pose, dtype=np.float64))
    local[..., 2] = np.unwrap(local[..., 2], axis=1)
    return to_actions(torch.from_numpy(local), prev2.double(), scale).float()


class DiffusionESPlanner:
    """Diffusion-ES implementing the :class:`~sah_cli.sim.types.Planner` protocol (module docstring)."""

    def __init__(self, cfg: DiffusionESConfig) -> None:
        self.cfg = cfg
        self.name = cfg.name
        self.rule = PDMClosedPlanner(cfg.rule)
        self.scorer = DiffusionESScorer(cfg.scorer)
        self.model, self.meta = load_model(cfg.model)
        self.schedule = mutation_schedule(cfg.search.iterations, cfg.search.mutation_k_start, cfg.search.mutation_k_end)
        self._reset()

    def _reset(self) -> None:
        self.generator = torch.Generator().manual_seed(int(self.cfg.seed))
        self.stats = PlannerStats()
        self._last: Trajectory | None = None
        self._record: dict = {}

    # ------------------------------------------------------------------------------------ protocol
    def initialize(self, init: PlannerInitialization) -> None:
        self.rule.initialize(init)
        self._dt = float(init.dt)
        self._reset()

    @property
    def last_trajectory(self) -> Trajectory | None:
        """The trajectory of the last call (None before the first)."""
        return self._last

    def frame_record(self) -> dict:
        """What the last call did (the per-frame trace; the loop adds the wall time)."""
        return self._record

    def compute_trajectory(self, inp: PlannerInput) -> Trajectory:
        replan = inp.iteration % self.cfg.replan_every == 0 or self._last is None
        rec = {"iteration": inp.iteration, "replan": replan, "best_score": math.nan, "best_pdm": math.nan,
               "chosen": "", "dropped": 0, "generations": 0}
        if not replan:
            self._record = rec
            return self._last
        ego = np.asarray(inp.ego_state, dtype=np.float64)
        rule_step = self.rule.propose(inp)
        if rule_step is None:  # no lane to follow: brake where we are (as PDM-Closed)
            self._last = self._brake(ego)
            rec["chosen"] = "brake"
        else:
            self._last = self._search(inp, ego, rule_step, rec)
        self._record = rec
        return self._last

    # ------------------------------------------------------------------------------------ steps
    def _brake(self, ego: np.ndarray) -> Trajectory:
        n = self.cfg.rule.proposals.proposal_steps
        poses = brake_trajectory(ego, n, self._dt, self.cfg.rule.emergency_brake, self.rule.params)[:, :3]
        states, commands = simulate_proposals_with_commands(ego, poses[None], self._dt)
        return Trajectory(states[0], self._dt, commands=commands[0], mode=RULE, info={"no_route": True})

    def _decode(self, actions: torch.Tensor, ego: np.ndarray, prev2: torch.Tensor, horizon: int) -> np.ndarray:
        """Members ``[N, 16, 3]`` -> world-frame reference poses ``[N, horizon, 3]`` (NaN rows kept)."""
        local = from_actions(actions.double(), prev2.double(), self.meta.action_scale).numpy()
        out = np.full((len(local), horizon, 3), np.nan)
        ok = finite_mask(local)
        if ok.any():
            out[ok] = local_to_global(local[ok], ego[:3], dt_out=self._dt, dt_in=FUTURE_DT_S)[:, :horizon]
        return out

    def _score(self, poses: np.ndarray, ego: np.ndarray, rule_step: RuleStep) -> np.ndarray:
        """``[N]`` Diffusion-ES scores of reference poses ``[N, H, 3]``, -inf for unusable ones."""
        scores = np.full(len(poses), -np.inf)
        ok = finite_mask(poses)
        if not ok.any():
            return scores
        states, commands = simulate_proposals_with_commands(ego, poses[ok], self._dt)
        sim_ok = finite_mask(states) & finite_mask(commands)
        idx = np.flatnonzero(ok)[sim_ok]
        if len(idx):
            res = self.scorer.score(states[sim_ok], rule_step.context)
            scores[idx] = np.where(np.isfinite(res.scores), res.scores, -np.inf)
        return scores

    def _search(self, inp: PlannerInput, ego: np.ndarray, rule_step: RuleStep, rec: dict) -> Trajectory:
        s = self.cfg.search
        horizon = rule_step.proposals.shape[1]
        feats = history_features(torch.from_numpy(np.array(inp.ego_history, dtype=np.float64)))
        hist, prev2 = feats.float(), prev2_poses(feats)
        eta = s.eta
        population = sample_actions(self.model, self.meta.schedule, hist, s.population, steps=s.initial_steps,
                                    eta=eta, generator=self.generator)
        if s.warm_start:
            warm = pdm_proposal_actions(np.asarray(rule_step.rollout.poses), ego, prev2, self.meta.action_scale,
                                        self._dt)
            population[-len(warm):] = warm

        def score(members: torch.Tensor) -> np.ndarray:
            return self._score(self._decode(members, ego, prev2, horizon), ego, rule_step)

        def mutate(members: torch.Tensor, k: int) -> torch.Tensor:
            return renoise_denoise(self.model, self.meta.schedule, hist, members, k, stride=s.mutation_stride,
                                   eta=eta, generator=self.generator)

        result = evolve(population, score(population), score, mutate, self.schedule, s.temperature, self.generator)
        return self._choose(inp, ego, rule_step, result, prev2, horizon, rec)

    def _choose(self, inp: PlannerInput, ego: np.ndarray, rule_step: RuleStep, result: SearchResult,
                prev2: torch.Tensor, horizon: int, rec: dict) -> Trajectory:
        """The argmax over the last generation and the PDM proposals, scored jointly."""
        poses = self._decode(result.population, ego, prev2, horizon)
        ok = finite_mask(poses)
        n = len(poses)
        step = joint_step(rule_step, self.scorer, ego, poses[ok], int(n - ok.sum()), n, self._dt)
        self.stats.learning_steps += 1
        self.stats.dropped_samples += step.dropped
        best = int(np.argmax(step.scores))
        rec.update(dropped=step.dropped, generations=result.generations, best_score=float(step.scores[best]),
                   best_pdm=step.p)
        if step.dropped:
            msg = f"iteration {inp.iteration}: {step.dropped} of {n} final members not finite, dropped"
            if len(self.stats.warnings) < 10:
                self.stats.warnings.append(msg)
            log.debug(msg)
        if not math.isfinite(float(step.scores[best])):  # not even a PDM proposal: brake where we are
            self.stats.warnings.append(f"iteration {inp.iteration}: no candidate has a finite score; braking")
            rec["chosen"] = "brake"
            return self._brake(ego)
        info = {"best_score": float(step.scores[best]), "best_pdm": step.p, "generations": result.generations,
                "best_per_generation": [round(float(b), 3) for b in result.best_per_generation]}
        order = np.argsort(-step.scores[step.num_rule:], kind="stable")[:LOGGED_PROPOSALS]
        shown = np.concatenate([rule_step.proposals[:, :, :3], step.proposals[order]], axis=0)
        if best < step.num_rule:
            if len(step.proposals) == 0:  # no finite member left: a fallback, not a PDM proposal winning
                self.stats.rule_fallbacks += 1
            rec["chosen"] = f"pdm{best}"
            return Trajectory(rule_step.states[best], self._dt, commands=rule_step.commands[best], mode=RULE,
                              proposals=shown, info=info)
        j = best - step.num_rule
        rec["chosen"] = "diffusion"
        return Trajectory(step.states[j], self._dt, commands=step.commands[j], mode=LEARNING, proposals=shown,
                          info=info)


def build_des_planner(cfg: dict) -> DiffusionESPlanner:
    """Diffusion-ES from the dict of ``conf/planner/diffusion_es.yaml`` (or ``diffusion_es_fast.yaml``).

    Raises:
        SahError: a bad key or value (the message names it), a missing or corrupt checkpoint.
    """
    from sah_cli.planners.diffusion_es.config import des_config_from_dict

    if not isinstance(cfg, dict):
        raise SahError(f"planner diffusion_es: config must be a mapping, got {type(cfg).__name__}")
    return DiffusionESPlanner(des_config_from_dict(cfg, "planner"))
