# SAH-Drive diffusion proposal model, feature_dim 16 (283,523 parameters)
name: d16
feature_dim: 16
num_layers: 8
num_heads: 8
ffn_dim: 1024
dropout: 0.0  # the paper: 0.1; its Bernoulli masks on the 1024-wide FFN cost half of a CPU training step
T: 100
schedule: cosine  # cosine | scaled_linear (the reference) | linear
prediction: v  # what the network regresses: v (default) | epsilon (the paper); the sampler always gets epsilon
clip_x0: 5.0  # clip of the predicted x0 in DDIM steps [standardised action units]
sample_steps: 5  # DDIM steps when sampling (sampler.DEFAULT_STEPS, measured by bench/diffusion_bench.py)
eta: 0.0  # DDIM stochasticity (0 = deterministic given the initial noise)
checkpoint: builtin:d16_mini.pt  # the shipped checkpoint (sah_cli/planners/diffusion/checkpoints/d16_mini.pt)
