# PDM-Closed's scorer (pdm_nuplan_facts.md A.11): score = (no at-fault collision x drivable area x
# driving direction) x weighted average of progress, TTC and comfort. Built by
# sah_cli.planners.pdm.build_scorer(cfg) (plain keys, no _target_).
kind: pdm
progress_weight: 5.0
ttc_weight: 5.0
comfort_weight: 2.0
progress_distance_threshold: 0.1  # [m] best gated progress below this: every proposal gets progress 1
clip_progress: true  # raw progress clipped at >= 0
direction_compliance: 2.0  # [m] longest oncoming-traffic run below this: 1.0
direction_violation: 6.0  # [m] below this: 0.5, else 0
ttc_offsets: [0, 3, 6, 9]  # [steps of dt] look-ahead of the projected ego box (0 .. 0.9 s)
ttc_stopped_speed: 5.0e-3  # [m/s] TTC skips steps at lower ego speed (null: never)
ttc_min_speed: 0.0  # [m/s] the box is projected at max(speed, this)
collision_stopped_speed: 0.05  # [m/s] ego / track counted as stopped at or below
ahead_angle_deg: 30.0  # [deg] object ahead of the rear axle within this angle
behind_angle_deg: 150.0  # [deg] object behind beyond this angle
map_box_reduction: 0.0  # [m] ego length and width reduced by this for the map checks
all_offroad_is_compliant: false  # every proposal off-road: drivable area 1 for all
comfort:  # strict bounds over the scored states
  min_lon_accel: -4.05  # [m/s^2]
  max_lon_accel: 2.40  # [m/s^2]
  max_abs_lat_accel: 4.89  # [m/s^2]
  max_abs_jerk: 8.37  # [m/s^3]
  max_abs_lon_jerk: 4.13  # [m/s^3]
  max_abs_yaw_accel: 1.93  # [rad/s^2]
  max_abs_yaw_rate: 0.95  # [rad/s]
