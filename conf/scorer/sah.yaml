# SAH-Drive's scorer (sah_drive_facts.md 1.4): score = scale x weighted average of progress, TTC,
# comfort, lane following and proximity; the multiplicative metrics (collision, drivable area,
# driving direction, speed limit) only gate progress, which is normalised over the whole batch.
kind: sah
progress_weight: 4.0
ttc_weight: 5.0
comfort_weight: 1.0
lane_following_weight: 1.0
proximity_weight: 5.0
scale: 100.0  # scores on a 0-100 scale
progress_distance_threshold: 0.1  # [m]
clip_progress: false  # SAH keeps negative raw progress
direction_compliance: 6.0  # [m]
direction_violation: 12.0  # [m]
ttc_offsets: [0, 3, 6, 9]  # [steps of dt]
ttc_stopped_speed: null  # [m/s] SAH never skips stopped steps
ttc_min_speed: 1.5  # [m/s] box projected at max(speed, 1.5 m/s)
collision_stopped_speed: 0.05  # [m/s]
ahead_angle_deg: 30.0  # [deg]
behind_angle_deg: 150.0  # [deg]
map_box_reduction: 0.4242640687119285  # [m] max_drivable_area_violation 0.3 m x sqrt(2)
all_offroad_is_compliant: true  # every proposal off-road: drivable area 1 for all
max_overspeed: 2.23  # [m/s] speed-limit loss = sum(overspeed) dt / (this x horizon)
max_lane_deviation: 10.0  # [m] lane following: position score 0 beyond
lane_following_every: 5  # [steps] every 5th state
lane_following_max_vertices: 50  # centerlines with more vertices are subsampled ...
lane_following_stride: 5  # ... by this stride
min_distance_to_lead: 1.0  # [m] proximity = clip(distance / this, 0, 1)
proximity_every: 10  # [steps] proximity at t = 0, 1, 2, 3, 4 s
comfort:
  min_lon_accel: -3.6  # [m/s^2]
  max_lon_accel: 2.0  # [m/s^2]
  max_abs_lat_accel: 4.89  # [m/s^2]
  max_abs_jerk: 8.37  # [m/s^3]
  max_abs_lon_jerk: 3.0  # [m/s^3] (nuPlan: 4.13)
  max_abs_yaw_accel: 1.93  # [rad/s^2]
  max_abs_yaw_rate: 0.95  # [rad/s]
