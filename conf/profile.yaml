# `sah profile`: per-frame planning time of PDM-Closed and SAH-Drive (the paper's runtime analysis, Fig. 5).
# Each planner runs each scenario once in this process, one after the other, with this config and
# planner=<planner>; every other key below is the one of conf/simulate.yaml. Overrides of planner.* keys
# apply to the profiled planners that have the key (planner.regulator.n_init=32: SAH-Drive only).
defaults:
  - planner: sah_drive  # replaced per planner; pick them with profile.planners
  - observation: auto
  - controller: auto
  - model: d16
  - _self_

profile:
  planners: [pdm_closed, sah_drive]  # pdm_closed is the baseline of the "x PDM" ratio
  # the paper's two: a regular nuPlan intersection of 15 s and an interPlan overtake of 30 s
  # (ids: `sah scenarios --split val14 --per-type 1`)
  scenarios: [val14/starting_straight_traffic_light_intersection_traversal/000, interplan/overtake/000]
  runs: []  # results.csv run folders (sah simulate planner=sah_drive, sah ablate): activation rate per split

scenario: null  # one scenario id: profiles this one instead of profile.scenarios
threads: 1  # torch intra-op threads while profiling (on a busy 2-core machine 2 threads slow the model down)
seed: 0
resume: true  # reuse the planner x scenario traces already in --out (same config)
cache_dir: null  # scenario cache; default $SAH_CACHE_DIR or ~/.cache/sah
max_steps: null  # stop each scenario after N iterations (debugging)
