"""Scenario recipes: one function per scenario type, and :func:`generate` with expert validation."""

from __future__ import annotations

import numpy as np

from sah_cli.scenario.recipes import longtail, regular
from sah_cli.scenario.recipes.common import RecipeRejected, expert_problems, realise
from sah_cli.scenario.scenario import Scenario
from sah_cli.types import LONG_TAIL_TYPES, NUPLAN_TYPES, SahError

#: Bump when a recipe, the expert driver or the towns change: cached splits are regenerated.
GENERATOR_VERSION = "gen-14"

RECIPES = {**regular.RECIPES, **longtail.RECIPES}
TOWN_CHOICES = {**regular.TOWN_CHOICES, **longtail.TOWN_CHOICES}
ALL_TYPES = NUPLAN_TYPES + LONG_TAIL_TYPES
MAX_TRIES = 25


class GenerationError(SahError):
    """No valid scenario could be drawn for a (type, seed) within MAX_TRIES attempts."""


def generate(scenario_type: str, scenario_id: str, seed: int, max_tries: int = MAX_TRIES,
             town: str | None = None) -> Scenario:
    """Draw a scenario of ``scenario_type`` from ``seed`` whose expert log is valid.

    Each attempt draws a layout, simulates the expert and checks the log (no collision, stays in
    the drivable area, no red light, reaches the goal / passes the obstacles). Failed attempts are
    redrawn with the next sub-seed, so the result is deterministic for a given seed. ``town``
    restricts the draw to one town (the single-city training pools).

    Raises:
        SahError: unknown type; GenerationError when no attempt is valid.
    """
    if scenario_type not in RECIPES:
        raise SahError(f"unknown scenario type '{scenario_type}'; valid types: {', '.join(ALL_TYPES)}")
    recipe = RECIPES[scenario_type]
    towns = TOWN_CHOICES[scenario_type]
    if town is not None:
        if town not in towns:
            raise SahError(f"scenario type '{scenario_type}' is not generated in {town} "
                           f"(towns: {', '.join(towns)})")
        towns = (town,)
    type_index = ALL_TYPES.index(scenario_type)
    reasons = []
    for attempt in range(max_tries):
        rng = np.random.default_rng([type_index, seed, attempt])
        town = towns[int(rng.integers(len(towns)))]
        try:
            plan = recipe(rng, town)
            scenario, log = realise(plan, scenario_id, scenario_type, seed, rng)
        except RecipeRejected as exc:
            reasons.append(f"{town}: {exc}")
            continue
        problems = expert_problems(scenario, log)
        if not problems:
            return scenario
        reasons.append(f"{town}: expert {problems[0]}")
    raise GenerationError(f"{scenario_id}: no valid {scenario_type} scenario from seed {seed} in {max_tries} "
                          f"attempts (last: {reasons[-1] if reasons else '-'})")
