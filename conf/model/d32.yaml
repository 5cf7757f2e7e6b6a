# SAH-Drive diffusion proposal model, feature_dim 32 (581,379 parameters)
name: d32
feature_dim: 32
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
checkpoint: null  # none shipped: train one with `sah train model=d32 --out DIR`, then model.checkpoint=DIR/best.pt
