# test14-hard split (scenario list in sah_cli/scenario/splits.py)
name: test14-hard
per_type: 20  # scenarios per type
limit: null  # use only the first N scenarios
