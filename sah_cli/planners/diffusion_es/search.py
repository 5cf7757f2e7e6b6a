"""The evolutionary search of Diffusion-ES as pure functions (``reference/diffusion_facts.md`` 1.6).

One generation: resample the population with replacement, with probability proportional to
exp(temperature x score) (softmax / MPPI-style selection, no elites), mutate every selected member
by a truncated renoise-denoise of k DDIM steps, and re-score the whole new population
(generational replacement: the old population is not kept). k follows
``int(linspace(k_start, k_end, iterations))``, so the mutations shrink over the generations.
The maths here knows nothing about trajectories: members are rows of a tensor, scores a vector.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch


def mutation_schedule(iterations: int, k_start: int = 5, k_end: int = 1) -> list[int]:
    """Truncated DDIM steps per generation: ``linspace(k_start, k_end, iterations)`` cast to int.

    >>> mutation_schedule(20)
    [5, 4, 4, 4, 4, 3, 3, 3, 3, 3, 2, 2, 2, 2, 2, 1, 1, 1, 1, 1]
    """
    if iterations < 0 or k_start < 1 or k_end < 1:
        raise ValueError(f"need iterations >= 0 and k >= 1, got {iterations}, {k_start}, {k_end}")
    return [int(k) for k in np.linspace(k_start, k_end, iterations)]


def selection_probabilities(scores: np.ndarray, temperature: float) -> np.ndarray:
    """``[N]`` softmax of ``temperature x scores``; members with a non-finite score get 0.

    Raises:
        ValueError: no score is finite (there is nothing to select).
    """
    s = np.asarray(scores, dtype=np.float64)
    ok = np.isfinite(s)
    if not ok.any():
        raise ValueError("selection: no member has a finite score")
    logits = np.where(ok, temperature * np.where(ok, s, 0.0), -np.inf)
    w = np.exp(logits - logits[ok].max())
    return w / w.sum()


def select(probabilities: np.ndarray, n: int, generator: torch.Generator) -> np.ndarray:
    """``[n]`` indices drawn with replacement from ``probabilities`` (from ``generator``)."""
    p = torch.as_tensor(probabilities, dtype=torch.float64)
    return torch.multinomial(p, n, replacement=True, generator=generator).numpy()


@dataclass(frozen=True, eq=False)
class SearchResult:
    """The last generation and what the search did.

    Attributes:
        population: ``[N, ...]`` the last generation's members.
        scores: ``[N]`` their scores (non-finite: dropped members).
        best_per_generation: ``[G + 1]`` best finite score of the initial and each later generation.
        generations: generations run after the initial one (fewer than asked when every score
            became non-finite).
    """

    population: torch.Tensor
    scores: np.ndarray
    best_per_generation: np.ndarray
    generations: int


def _best(scores: np.ndarray) -> float:
    s = np.asarray(scores, dtype=np.float64)
    return float(s[np.isfinite(s)].max()) if np.isfinite(s).any() else float("nan")


def evolve(population: torch.Tensor, scores: np.ndarray, score: Callable[[torch.Tensor], np.ndarray],
           mutate: Callable[[torch.Tensor, int], torch.Tensor], schedule: list[int], temperature: float,
           generator: torch.Generator) -> SearchResult:
    """Run the generations of ``schedule`` from a scored initial population.

    Args:
        population: ``[N, ...]`` initial members; scores: ``[N]`` their scores.
        score: members ``[N, ...]`` -> ``[N]`` scores (non-finite for unusable members).
        mutate: (selected members, k) -> mutated members of the same shape.
        schedule: k of every generation (:func:`mutation_schedule`).
    Returns:
        The last generation. The search stops early (keeping the last generation that had a
        finite score) when a generation has none.
    """
    n = population.shape[0]
    best = [_best(scores)]
    done = 0
    for k in schedule:
        if not np.isfinite(scores).any():
            break
        idx = select(selection_probabilities(scores, temperature), n, generator)
        children = mutate(population[torch.as_tensor(idx)], k)
        child_scores = np.asarray(score(children), dtype=np.float64)
        done += 1
        best.append(_best(child_scores))
        if not np.isfinite(child_scores).any():
            break
        population, scores = children, child_scores
    return SearchResult(population, np.asarray(scores, dtype=np.float64), np.asarray(best), done)
