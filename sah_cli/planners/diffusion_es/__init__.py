"""Diffusion-ES (Yang et al., CVPR 2024), the baseline: evolutionary search over diffusion samples.

:mod:`.config` (keys and defaults), :mod:`.search` (selection, mutation schedule, the generation
loop as pure functions), :mod:`.scorer` (the Diffusion-ES scorer), :mod:`.planner` (the planner:
warm start with PDM-Closed's proposals, decoding, scoring, final choice).
"""
