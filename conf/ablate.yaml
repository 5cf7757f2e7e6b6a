# `sah ablate` (not implemented yet)
seed: 0
