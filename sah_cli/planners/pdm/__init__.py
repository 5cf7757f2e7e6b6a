"""PDM-Closed, the rule-based planner, and its scorers (PDM's and SAH-Drive's variant).

Stages, in the order of a planner call: :mod:`.centerline` (route, starting lane, centerline),
:mod:`.forecast` (constant-velocity forecast), :mod:`.drivable` (drivable polygons, ego areas),
:mod:`.proposals` (IDM unroll along the paths), the rollout (:func:`sah_cli.sim.lqr.simulate_proposals`),
:mod:`.scorer` / :mod:`.sah_scorer`, :mod:`.emergency`; :mod:`.planner` runs them.
"""

from sah_cli.planners.pdm.config import (PDMClosedConfig, PDMScorerConfig, SAHScorerConfig, planner_config_from_dict,
                                         scorer_config_from_dict)
from sah_cli.planners.pdm.planner import PDMClosedPlanner, RuleStep, build_pdm_planner, build_scorer
from sah_cli.planners.pdm.sah_scorer import SAHScorer
from sah_cli.planners.pdm.scorer import PDMScorer, ScoreResult, ScoringContext

__all__ = [
    "PDMClosedConfig", "PDMClosedPlanner", "PDMScorer", "PDMScorerConfig", "RuleStep", "SAHScorer",
    "SAHScorerConfig", "ScoreResult", "ScoringContext", "build_pdm_planner", "build_scorer",
    "planner_config_from_dict", "scorer_config_from_dict",
]
