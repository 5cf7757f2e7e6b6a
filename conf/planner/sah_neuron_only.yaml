# SAH-Drive ablation, Table 3 'Decision Neuron': only the STDP neuron (the larger weight wins, a tie keeps the label)
# (reference/sah_drive_facts.md 1.10).
defaults:
  - sah_drive
  - _self_

name: sah_neuron_only
decision: neuron_only
