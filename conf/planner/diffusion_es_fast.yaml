# Diffusion-ES with a budget for this 2-core CPU (the cost per call of both configs is in docs/fidelity.md):
# everything as conf/planner/diffusion_es.yaml except the search budget below.
defaults:
  - diffusion_es
  - _self_

name: diffusion_es_fast
search:
  population: 32  # (128)
  iterations: 5  # (20): k = int(linspace(5, 1, 5)) = 5, 4, 3, 2, 1
  initial_steps: 5  # (100) DDIM steps of the initial population (the checkpoint's sampling setting)
