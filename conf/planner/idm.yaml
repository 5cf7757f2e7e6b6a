# nuPlan's IDM planner along the route centerline (sah_cli/planners/idm.py)
name: idm
target_velocity: 10.0  # [m/s] where the map has no speed limit
use_speed_limit: true  # drive at the lane speed limit where there is one
min_gap_to_lead_agent: 1.0  # [m]
headway_time: 1.5  # [s]
accel_max: 1.0  # [m/s^2]
decel_max: 3.0  # [m/s^2]
samples: 16  # trajectory samples ...
sample_interval: 0.5  # ... every 0.5 s (8 s)
