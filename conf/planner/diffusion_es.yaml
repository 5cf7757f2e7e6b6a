# Diffusion-ES baseline: not implemented yet (its own issue)
name: diffusion_es
