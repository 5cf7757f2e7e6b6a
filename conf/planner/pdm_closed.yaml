# PDM-Closed (Dauner et al. 2023), the rule-based planner: pdm_nuplan_facts.md section A.
# Plain keys, no _target_: sah_cli.planners.pdm.build_pdm_planner(cfg) builds it from this dict.
name: pdm_closed
scorer: pdm  # conf/scorer/<name>.yaml (pdm or sah), or an inline mapping of scorer keys
proposals:
  lateral_offsets: [-1.0, 1.0]  # [m] parallel paths besides the centerline (+ = left)
  proposal_steps: 40  # [steps] simulated and scored horizon (4 s)
  output_steps: 80  # [steps] output horizon (8 s)
  dt: 0.1  # [s] proposal = output = simulation interval
idm:
  speed_limit_fractions: [0.2, 0.4, 0.6, 0.8, 1.0]  # IDM target speeds, fractions of the lane speed limit
  fallback_target_velocity: 15.0  # [m/s] speed limit when the lane has none
  min_gap: 1.0  # [m] s0
  headway: 1.5  # [s] T
  accel_max: 1.5  # [m/s^2] a (also the upper clip)
  decel_max: 3.0  # [m/s^2] b (also the lower clip)
  exponent: 10.0  # delta
  lead_update_rate: 2  # [steps] lead agent searched every 2nd step, copied in between
  zero_first_lead: false  # true: PDM's quirk, the first IDM step sees an all-zero lead state
route:
  search_depth: 30  # [roadblocks] route window searched by Dijkstra for the centerline
  candidate_radius: 1.0  # [m] half side of the square around the rear axle for roadblock candidates
  max_heading_error: 0.7853981633974483  # [rad] (pi / 4) a candidate lane qualifies below this ...
  max_displacement: 3.0  # [m] ... and this distance to its nearest baseline vertex
  backward_depth: 15  # [roadblocks] BFS from the first route roadblock back to the ego
  forward_depth: 30  # [roadblocks] BFS from the ego to the route, and to fill route gaps
  forward_targets: 3  # the forward BFS may join the route at one of its first 3 roadblocks
  loop_overlap_area: 1.0  # [m^2] a connector overlapping an earlier one by more ends the route
forecast:
  map_radius: 50.0  # [m] objects and drivable polygons around the ego centre
  sample_every: 2  # [steps] one forecast sample every 0.2 s
  max_vehicles: 50  # nearest objects kept per class
  max_pedestrians: 25
  max_bicycles: 10
  max_static: 50
emergency_brake:
  enabled: true
  max_time_to_collision: 2.0  # [s] brake when the best proposal collides at fault this soon ...
  max_ego_speed: 5.0  # [m/s] ... and the ego is not faster
  moving_speed: 0.2  # [m/s] above: proportional brake, below: stopping controller
  moving_gain: 10.0  # [1/s] u = -gain v
  velocity_factor: 1.1  # correcting velocity = factor (v + u)
  stop_p_gain: 4.0  # [1/s]
  stop_d_gain: 1.0
  min_accel: -4.05  # [m/s^2] clip of u
  max_accel: 2.40  # [m/s^2]
