"""The learning branch of SAH-Drive: diffusion proposals, their simulation, and the joint scoring.

Stage: learning step of the SAH planner (``reference/sah_drive_facts.md`` 1.5). The model
proposes ``N`` sequences of 16 poses at 0.5 s in the ego frame; they are resampled to the
simulation step with the heading unwrapped (0 .. 8 s), moved to the world frame at the rear axle,
cut to the scored horizon (4 s: only the first 8 waypoints matter, as in the reference), tracked
by the batched LQR + bicycle, and scored **together with** the 15 PDM proposals, so progress is
normalised over the joint batch. Samples that are not finite (before or after the simulation)
are dropped and counted.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sah_cli.planners.diffusion.checkpoint import CheckpointMeta, load_checkpoint, propose
from sah_cli.planners.diffusion.sampler import FUTURE_DT_S, finite_mask, local_to_global
from sah_cli.planners.hybrid.config import ModelSection
from sah_cli.planners.pdm.planner import RuleStep
from sah_cli.sim.lqr import simulate_proposals_with_commands

_MODELS: dict[tuple, tuple] = {}


def load_model(section: ModelSection):
    """(model, meta) of the configured checkpoint, loaded once per process and file version.

    Raises:
        SahError: missing, corrupt or mismatching checkpoint (one line naming the train command).
    """
    from sah_cli.planners.diffusion.checkpoint import resolve_checkpoint

    path = resolve_checkpoint(section.checkpoint, section.name)
    try:
        stamp = os.stat(path).st_mtime_ns
    except OSError:
        stamp = None  # load_checkpoint reports it
    key = (str(Path(path).resolve()) if stamp else str(path), stamp, tuple(sorted(section.expected().items())))
    if key not in _MODELS or stamp is None:
        _MODELS[key] = load_checkpoint(path, expect=section.expected() or None, model_name=section.name)
    return _MODELS[key]


@dataclass(frozen=True, eq=False)
class LearningStep:
    """One learning step's proposals and the joint scoring.

    Attributes:
        proposals: ``[M, K, 3]`` the finite diffusion reference poses (world frame, rear axle).
        states, commands: their simulated states ``[M, K, S]`` and tracker commands ``[M, K-1, 2]``.
        scores: ``[15 + M]`` joint SAH scores (PDM proposals first), non-finite ones as -inf.
        requested: N, the samples drawn; dropped: how many were not finite.
    """

    proposals: np.ndarray
    states: np.ndarray
    commands: np.ndarray
    scores: np.ndarray
    requested: int
    dropped: int

    @property
    def num_rule(self) -> int:
        return len(self.scores) - len(self.proposals)

    @property
    def best_rule(self) -> int:
        return int(np.argmax(self.scores[: self.num_rule]))

    @property
    def best_learning(self) -> int | None:
        """Index into ``proposals`` of the best diffusion proposal (None when there is none)."""
        if len(self.proposals) == 0:
            return None
        return int(np.argmax(self.scores[self.num_rule:]))

    @property
    def p(self) -> float:
        """The best PDM score of the joint scoring."""
        return float(self.scores[self.best_rule])

    @property
    def d(self) -> float:
        """The best diffusion score (nan when no proposal is left)."""
        best = self.best_learning
        return float("nan") if best is None else float(self.scores[self.num_rule + best])


def sample_world_proposals(model, meta: CheckpointMeta, ego_history: np.ndarray, n: int, num_poses: int, dt: float,
                           generator: torch.Generator, steps: int | None, eta: float | None
                           ) -> tuple[np.ndarray, int]:
    """``N`` diffusion samples as world-frame reference poses ``[M, num_poses, 3]`` (M <= N finite ones).

    Args:
        ego_history: ``[H, S]`` ego states (world frame, last row = now).
        num_poses: poses kept from t = 0 (41: the 4 s scored horizon at 0.1 s).
    Returns:
        (poses, number of non-finite samples dropped).
    """
    local = propose(model, meta, ego_history, n, steps=steps, eta=eta, generator=generator).numpy()
    ok = finite_mask(local)
    if not ok.any():
        return np.zeros((0, num_poses, 3)), int(n)
    world = local_to_global(local[ok], np.asarray(ego_history[-1, :3], dtype=np.float64), dt_out=dt,
                            dt_in=FUTURE_DT_S)
    keep = finite_mask(world)
    return world[keep, :num_poses], int(n - keep.sum())


def joint_step(rule: RuleStep, scorer, ego_state: np.ndarray, poses: np.ndarray, dropped: int, requested: int,
               dt: float) -> LearningStep:
    """Simulate the diffusion proposals and score them with the rule step's 15 (same context).

    The PDM proposals are not simulated again: their states from the rule step are the same.
    """
    if len(poses):
        states, commands = simulate_proposals_with_commands(ego_state, poses, dt)
        ok = np.isfinite(states.reshape(len(states), -1)).all(axis=1) & np.isfinite(
            commands.reshape(len(commands), -1)).all(axis=1)
        dropped += int((~ok).sum())
        poses, states, commands = poses[ok], states[ok], commands[ok]
    else:
        states = np.zeros((0, *rule.states.shape[1:]))
        commands = np.zeros((0, rule.states.shape[1] - 1, 2))
    joint = np.concatenate([rule.states, states], axis=0)
    scores = np.asarray(scorer.score(joint, rule.context).scores, dtype=np.float64)
    scores = np.where(np.isfinite(scores), scores, -np.inf)
    return LearningStep(poses, states, commands, scores, requested, dropped)
