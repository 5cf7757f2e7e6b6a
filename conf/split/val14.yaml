# val14 split (scenario list in sah_cli/scenario/splits.py)
name: val14
per_type: 20  # scenarios per type
limit: null  # use only the first N scenarios
