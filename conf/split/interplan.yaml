# interplan split (scenario list in sah_cli/scenario/splits.py)
name: interplan
per_type: 10  # scenarios per type
limit: null  # use only the first N scenarios
