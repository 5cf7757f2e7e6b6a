# Diffusion-ES (Yang et al., CVPR 2024), the baseline: evolutionary search over the diffusion model's
# samples, warm-started with PDM-Closed's 15 proposals (sah_cli/planners/diffusion_es/). The faithful
# budget of reference/diffusion_facts.md 1.6-1.8: 100 + 51 denoiser passes at batch 128 and 22
# batched LQR-simulate + score calls per replan. conf/planner/diffusion_es_fast.yaml is the
# measured, cheaper variant for this 2-core CPU.
defaults:
  - pdm_closed@rule  # the warm-start proposals and the scoring context (8 s IDM poses, 4 s simulated)
  - _self_

name: diffusion_es
seed: ${seed}  # seeds all sampling (initial noise, selection, mutation noise) once per scenario
model: ${model}  # the diffusion model (`model=d16|d8|d32`, `model.checkpoint=PATH`; default the shipped d16)
scorer: diffusion_es  # conf/scorer/diffusion_es.yaml (it also replaces rule.scorer)
controller: command_replay  # what controller=auto picks: Diffusion-ES's one-stage controller plays the commands
replan_every: 5  # _replan_freq [iterations of 0.1 s]: between replans the last trajectory is returned
search:
  population: 128  # predictions_per_sample set by the planner
  iterations: 20  # cem_iters
  temperature: 0.1  # selection probability ~ exp(temperature x score), score on 0-100 (= exp(0.1 x -cost))
  mutation_k_start: 5  # k = int(linspace(5, 1, iterations)) truncated DDIM steps per generation
  mutation_k_end: 1
  mutation_stride: 1  # training timesteps per mutation step: renoise to t = k stride - 1 (1: Diffusion-ES)
  initial_steps: 100  # DDIM steps of the initial population (Diffusion-ES: set_timesteps(T), all 100)
  eta: 0.0  # DDIM stochasticity (Diffusion-ES's per-step heuristic is 0.01-0.14: almost deterministic)
  warm_start: true  # the last 15 members of the initial population are PDM-Closed's 15 proposals
