# SAH-Drive (ICML 2025), the scenario-aware hybrid planner: sah_cli/planners/hybrid/.
# Every constant of reference/sah_drive_facts.md 1.1-1.10, with its paper name. The five ablations of
# the paper's Table 3 (sah_rule_only, sah_learning_only, sah_score_rule, sah_scenario_rule,
# sah_neuron_only) compose this file and change only what they change.
defaults:
  - pdm_closed@rule  # the rule branch: PDM-Closed's proposals, with the SAH scorer and a 4 s horizon
  - _self_

name: sah_drive
seed: ${seed}  # seeds the diffusion sampling once per scenario (the reference's SEED)
model: ${model}  # the proposal model (`model=d16|d8|d32`, `model.checkpoint=PATH`; default the shipped d16)
controller: command_replay  # what controller=auto picks: SAH's one-stage controller plays the stored commands
rule:
  name: pdm_closed
  scorer: sah  # conf/scorer/sah.yaml: weighted-only score on 0-100, multiplicative terms gate progress
  proposals:
    output_steps: 40  # [steps] SAH outputs the simulated 4 s, not PDM-Closed's 8 s IDM poses
emergency_brake: true  # apply PDM's emergency brake to the rule trajectory (false: the reference computes and discards it)
schedule:
  replan_every: 5  # replan_freq [iterations of 0.1 s]: between replans the last trajectory is returned
  diffusion_every_rule: 10  # diffusion_freq_low: the learning step's period while the label is rule
  diffusion_every_learning: 5  # diffusion_freq_high: ... while the label is learning
  confident_score: 95.0  # a best diffusion score above this keeps the low frequency in the learning label
regulator:
  n_init: 256  # N at the first learning step
  n_min: 32  # N_min
  n_max: 256  # N_max
  tau: 98.0  # tau: best diffusion score above -> N / 2, below -> 2 N
fusion:
  alpha: 5.0  # alpha of the exponential weighting (0-100 score scale)
neuron:
  s1: 85.0  # s1 "excellent": the STDP reference score (s_post)
  s2: 73.0  # s2 "poor": the score rule's threshold
  a_plus: 1.0  # A+
  a_minus: 0.5  # A-
  tau_plus: 2.0  # tau+
  tau_minus: 2.0  # tau-
  w_learning: 0.5  # w_r at the start
  w_rule: 0.5  # w_c at the start
  tie_low: 0.01  # both weights below -> counts as preferring learning
  tie_high: 0.99  # both weights above -> counts as preferring rule
scenario:
  trapped_score: 80.0  # both best scores below this ...
  n_p: 5  # ... for n_p consecutive learning steps: trapped -> learning
  excellent_score: 93.0  # the best PDM score above this ...
  n_e: 6  # ... for n_e consecutive learning steps -> rule
  max_agents_ahead: 3  # more agents in the proposal corridors block the switch to learning
decision: full  # full | score_rule | neuron_only | scenario_rule (the reference's ablation_dual_timescale)
force: none  # none | rule | learning (the reference's ablation_planner): forces the label after the decision
