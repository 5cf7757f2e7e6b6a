# SAH-Drive ablation, Table 3 'Scenario Rule': only the scenario-based rule (trapped -> learning, excellent PDM or a red light -> rule)
# (reference/sah_drive_facts.md 1.10).
defaults:
  - sah_drive
  - _self_

name: sah_scenario_rule
decision: scenario_rule
