# `sah report RUN_DIR... [key=value ...]`: the paper's Tables 1 and 2 from run folders
# (sah simulate / ablate / study outputs), beside the published figures.
seed: 0  # seed of the bootstrap resampling (the intervals are deterministic under it)

report:
  tables: [1, 2]  # 1: interPlan per scenario type; 2: planner x split x reactive / non-reactive
  bootstrap:
    resamples: 2000  # bootstrap resamples of the scenarios per score
    confidence: 0.95  # coverage of the interval
  plots: true  # table1.png / table2.png: per-column bars per planner with the intervals
