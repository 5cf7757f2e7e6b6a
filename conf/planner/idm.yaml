# nuPlan's IDM planner along the route centerline (sah_cli/planners/idm.py)
name: idm
target_velocity: 10.0  # [m/s] the IDM target speed; nuPlan's planner always drives at it (its
                       # attempt to use the speed limit is a no-op, see sah_cli/planners/idm.py)
use_speed_limit: false  # true: target the starting lane's limit (at least the ego's speed) instead
min_gap_to_lead_agent: 1.0  # [m]
headway_time: 1.5  # [s]
accel_max: 1.0  # [m/s^2]
decel_max: 3.0  # [m/s^2]
samples: 16  # trajectory samples ...
sample_interval: 0.5  # ... every 0.5 s (8 s)
occupancy_map_radius: 40.0  # [m] objects farther from the ego's centre are not seen (nuPlan: 40)
