# training log pool 'singapore' (regular-type logs, 2 s history + 15 s; see sah_cli/scenario/splits.py POOLS)
name: singapore
per_type: null  # logs per type (default: the pool's size)
limit: null
