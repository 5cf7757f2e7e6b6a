# Diffusion-ES's scorer (diffusion_facts.md 1.7): SAH-Drive's metric set (Diffusion-ES's pdm_scorer is the
# one SAH-Drive forked) with Diffusion-ES's weights, and PDM's aggregation: score = scale x (no at-fault
# collision x drivable area x driving direction x speed limit) x weighted average of progress 2, TTC 5,
# comfort 5, lane following 1, proximity 5. Built by sah_cli.planners.diffusion_es.scorer (kind diffusion_es;
# every other key is a key of conf/scorer/sah.yaml).
kind: diffusion_es
progress_weight: 2.0
ttc_weight: 5.0
comfort_weight: 5.0
lane_following_weight: 1.0
proximity_weight: 5.0
scale: 100.0  # scores on 0-100: Diffusion-ES's cost is -100 x its PDM score
progress_distance_threshold: 0.1  # [m]
clip_progress: false
direction_compliance: 2.0  # [m] Diffusion-ES 2 m (SAH-Drive: 6 m; sah_drive_facts.md 1.1)
direction_violation: 6.0  # [m] Diffusion-ES 6 m (SAH-Drive: 12 m)
ttc_offsets: [0, 3, 6, 9]  # [steps of dt]
ttc_stopped_speed: null  # [m/s] stopped steps are not skipped
ttc_min_speed: 1.5  # [m/s] box projected at max(speed, 1.5 m/s) (ttc_fixed_speed=False)
collision_stopped_speed: 0.05  # [m/s]
ahead_angle_deg: 30.0  # [deg]
behind_angle_deg: 150.0  # [deg]
map_box_reduction: 0.4242640687119285  # [m] max_drivable_area_violation 0.3 m x sqrt(2)
all_offroad_is_compliant: true  # every candidate off-road: drivable area 1 for all
max_overspeed: 2.23  # [m/s] speed-limit term = 1 - sum(overspeed) dt / (this x horizon), floored at 0
max_lane_deviation: 10.0  # [m] lane following: position score 0 beyond
lane_following_every: 5  # [steps]
lane_following_max_vertices: 50
lane_following_stride: 5
min_distance_to_lead: 1.0  # [m] proximity = clip(distance / this, 0, 1)
proximity_every: 10  # [steps]
comfort:  # comfort_config of the Diffusion-ES planner yaml
  min_lon_accel: -3.6  # [m/s^2]
  max_lon_accel: 2.0  # [m/s^2]
  max_abs_lat_accel: 4.89  # [m/s^2]
  max_abs_jerk: 8.37  # [m/s^3]
  max_abs_lon_jerk: 3.0  # [m/s^3]
  max_abs_yaw_accel: 1.93  # [rad/s^2]
  max_abs_yaw_rate: 0.95  # [rad/s]
