# `sah train` (not implemented yet)
seed: 0
