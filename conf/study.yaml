# `sah study model-size|dataset-size`: the paper's Tables 4 and 5 (sah_cli/experiments/study.py).
# Each row gets a diffusion checkpoint (trained by `sah train` into <out>/train/<row>/, resumed; or given;
# or the shipped d16) and is simulated by one `sah simulate` run of SAH-Drive into <out>/sim/<row>/.
# The keys below are those of conf/simulate.yaml and apply to every simulation. Overrides of
# train.*, dataset.per_type, dataset.val_every and workers go to every training run (conf/train.yaml:
# e.g. the step budget train.epochs=14 train.steps_per_epoch=225); seed, cache_dir and model.* go to both.
defaults:
  - split: interplan
  - planner: sah_drive
  - observation: auto
  - controller: auto
  - model: d16  # replaced per row (model=<row's model> model.checkpoint=<its checkpoint>)
  - worker: process
  - _self_

study:
  name: null  # model-size | dataset-size: the first argument of `sah study`
  model_size:
    models: [d8, d16, d32]  # the rows of Table 4
    dataset: mini  # what every model-size row is trained on
  dataset_size:
    datasets: [mini, mini_singapore, mini_singapore_boston]  # the rows of Table 5
    model: d16  # the model every dataset-size row trains
  checkpoints:  # model-size: use this file for the model instead of training it (study.checkpoints.d8=PATH)
    d8: null
    d16: null
    d32: null
  reuse_shipped: true  # (d16, mini): use the shipped checkpoint when the training settings are those it was trained with
  checkpoint: best  # best | last: which epoch of each training run SAH-Drive loads

seed: 0
logs: false  # write one MCAP simulation log per scenario under <out>/sim/<row>/logs
viz: false  # draw each simulated run as a PNG under <out>/sim/<row>/viz
resume: true  # skip scenarios already finished in <out>/sim/<row> (same config)
cache_dir: null  # scenario / log-pool cache; default $SAH_CACHE_DIR or ~/.cache/sah
max_steps: null  # stop each scenario after N iterations (debugging)
