# SAH-Drive ablation, Table 3 'Learning-Based': the label is forced to learning; the output is still the fused trajectory, so it is the best PDM proposal whenever PDM scores more than about 1 point higher
# (reference/sah_drive_facts.md 1.10).
defaults:
  - sah_drive
  - _self_

name: sah_learning_only
force: learning
