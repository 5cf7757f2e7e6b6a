# SAH-Drive ablation, Table 3 'Rule-Based': the label is forced to rule after every decision (still 2 Hz replanning, the SAH scorer, a 4 s horizon, and the diffusion model sampled at 1 Hz; not the original PDM-Closed)
# (reference/sah_drive_facts.md 1.10).
defaults:
  - sah_drive
  - _self_

name: sah_rule_only
force: rule
