# `sah scenarios`: list and render the scenarios of a split.
defaults:
  - split: interplan
  - _self_

format: table  # table | csv
render: null  # folder to write one PNG per listed scenario
per_type: null  # list at most N scenarios of each type
workers: null  # generation processes (default: the available cores)
cache_dir: null  # default: $SAH_CACHE_DIR or ~/.cache/sah
mine: false  # test14-hard only: mine the list again (PDM-Closed on the pool, every core) and rewrite split.list
