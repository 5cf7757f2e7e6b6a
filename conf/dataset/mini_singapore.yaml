# mini + the Singapore pool (224 + 923 logs)
name: mini_singapore
per_type: null  # logs per scenario type of each pool (default: the pool's size)
val_every: 10  # every 10th log of each pool is held out for validation
