# `sah study` (not implemented yet)
seed: 0
