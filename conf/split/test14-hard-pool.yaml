# test14-hard-pool split (scenario list in sah_cli/scenario/splits.py)
name: test14-hard-pool
per_type: 100  # scenarios per type
limit: null  # use only the first N scenarios
