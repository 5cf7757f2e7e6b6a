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
  epochs: 14  # 14 x 225 = 3,150 steps on mini (the paper: 10 epochs, ~9.2k steps at batch 16)
  batch_size: 64  # the paper: 16
  lr: 1.0e-3  # AdamW; the paper's 1e-4 reaches val minADE 3.05 m vs 1.71 m for 1e-3 after 2,000 steps
  weight_decay: 5.0e-4  # the paper's value
  betas: [0.9, 0.999]
  lr_schedule: cosine  # constant (the paper) | cosine (decay to 0 over the run)
  warmup_steps: 100  # linear warm-up (the paper: none)
  grad_clip: null  # max gradient norm (null: none, as the paper)
  ema: null  # EMA decay of the sampling weights (null: none)
  augment_p: 0.5  # SAH ramped pose-offset augmentation
  steps_per_epoch: null  # null: one pass over the training windows
  val_windows: 128  # validation windows for the sample metrics (evenly spread over the held-out logs)
  val_samples: 64  # proposals per validation window (minADE / minFDE over these)
  val_loss_windows: 2048  # validation windows for the loss (v-MSE)
  threads: 2  # torch threads (null: torch's default)
  resume: auto  # auto: resume when the run folder has last.pt | true: require it | false: start over
