# training log pool 'mini' (regular-type logs, 2 s history + 15 s; see sah_cli/scenario/splits.py POOLS)
name: mini
per_type: null  # logs per type (default: the pool's size)
limit: null
