# real Argoverse 2 sensor logs (sah_cli/scenario/av2.py): every log folder under root
name: av2
root: null  # folder of AV2 log folders; default: the sample shipped with sah (sah_cli/data/argoverse2)
speed_limit: null  # [m/s] AV2 maps have no speed limits: null = the per-city default (docs/fidelity.md)
per_type: null
limit: null
