# nuPlan's IDM planner along the route centerline (sah_cli/planners/idm.py)
name: idm
target_velocity: 10.0  # [m/s] the IDM target where the starting lane has no speed limit
use_speed_limit: true  # the starting lane's limit, at least the ego's speed, fixed at the first call
                       # (nuPlan devkit v1.x); false: always target_velocity (devkit v0.2's setter bug)
min_gap_to_lead_agent: 1.0  # [m]
headway_time: 1.5  # [s]
accel_max: 1.0  # [m/s^2]
decel_max: 3.0  # [m/s^2]
samples: 16  # trajectory samples ...
sample_interval: 0.5  # ... every 0.5 s (8 s)
occupancy_map_radius: 40.0  # [m] objects farther from the ego's centre are not seen (nuPlan: 40)
