# training windows of the 'mini' log pool (224 logs, all four towns; 15,904 windows)
name: mini
per_type: null  # logs per scenario type of each pool (default: the pool's size)
val_every: 10  # every 10th log of each pool is held out for validation
