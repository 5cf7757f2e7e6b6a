# test14-random split (scenario list in sah_cli/scenario/splits.py)
name: test14-random
per_type: 20  # scenarios per type
limit: null  # use only the first N scenarios
