# `sah profile` (not implemented yet)
seed: 0
