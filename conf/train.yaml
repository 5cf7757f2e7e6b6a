# `sah train`: train the diffusion proposal model on a log pool (sah_cli/planners/diffusion/train.py).
defaults:
  - model: d16
  - dataset: mini
  - _self_

seed: 0
out: null  # run folder (--out; default outputs/train/<time>)
dry_run: false  # --dry-run: print parameters and dataset sizes, then exit
cache_dir: null  # default: $SAH_CACHE_DIR or ~/.cache/sah (logs and cached windows)
workers: null  # log generation processes (default: the available cores)

train:
  epochs: 10
  batch_size: 64
  lr: 1.0e-4  # AdamW, the paper's value
  weight_decay: 5.0e-4  # the paper's value
  betas: [0.9, 0.999]
  lr_schedule: constant  # constant (the paper) | cosine
  warmup_steps: 0
  grad_clip: null  # max gradient norm (null: none, as the paper)
  ema: null  # EMA decay of the sampling weights (null: none)
  augment_p: 0.5  # SAH ramped pose-offset augmentation
  steps_per_epoch: null  # null: one pass over the training windows
  val_windows: 192  # validation windows for the sample metrics (evenly spread over the held-out logs)
  val_samples: 64  # proposals per validation window (minADE / minFDE over these)
  val_loss_windows: 2048  # validation windows for the epsilon-MSE
  threads: 2  # torch threads (null: torch's default)
  resume: auto  # auto: resume when the run folder has last.pt | true: require it | false: start over
