# `sah simulate` (not implemented yet)
seed: 0
