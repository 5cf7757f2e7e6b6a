# `sah report` (not implemented yet)
seed: 0
