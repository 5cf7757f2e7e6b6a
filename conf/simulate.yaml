# `sah simulate`: closed-loop simulation of a split with a planner.
defaults:
  - split: interplan
  - planner: idm
  - observation: auto
  - controller: auto
  - model: d16
  - worker: process
  - _self_

seed: 0
logs: false  # write one MCAP simulation log per scenario under <out>/logs (Foxglove-readable)
viz: false  # draw each simulated run as a PNG under <out>/viz
resume: true  # skip scenarios already finished in --out (same config)
cache_dir: null  # scenario cache; default $SAH_CACHE_DIR or ~/.cache/sah
max_steps: null  # stop each scenario after N iterations (debugging)
