# SAH-Drive ablation, Table 3 'Score Rule': only the score-based switching rule (PDM poor -> learning, diffusion poor -> rule)
# (reference/sah_drive_facts.md 1.10).
defaults:
  - sah_drive
  - _self_

name: sah_score_rule
decision: score_rule
