# mini + the Singapore and Boston pools (224 + 923 + 1,012 logs)
name: mini_singapore_boston
per_type: null  # logs per scenario type of each pool (default: the pool's size)
val_every: 10  # every 10th log of each pool is held out for validation
