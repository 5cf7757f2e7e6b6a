# `sah ablate`: SAH-Drive and its ablation variants on one split -> the paper's Table 3.
# Each variant is one `sah simulate` run into <out>/<variant>/ with this config and planner=<variant>;
# every other key below is the one of conf/simulate.yaml and applies to all variants.
defaults:
  - split: interplan
  - planner: sah_drive  # replaced per variant; pick the variants with ablate.variants
  - observation: auto
  - controller: auto
  - model: d16
  - worker: process
  - _self_

ablate:
  # sah_drive (the full planner, "Original") must be among them: every change is measured against it
  variants: [sah_drive, sah_rule_only, sah_learning_only, sah_score_rule, sah_scenario_rule, sah_neuron_only]
  # the paired difference of each variant's overall score against the full planner's (the table's last
  # column): percentile bootstrap over the scenarios both ran, seeded by `seed`
  bootstrap:
    resamples: 2000
    confidence: 0.95

seed: 0
logs: false  # write one MCAP simulation log per scenario under <out>/<variant>/logs
viz: false  # draw each simulated run as a PNG under <out>/<variant>/viz
resume: true  # skip scenarios already finished in <out>/<variant> (same config)
cache_dir: null  # scenario cache; default $SAH_CACHE_DIR or ~/.cache/sah
max_steps: null  # stop each scenario after N iterations (debugging)
