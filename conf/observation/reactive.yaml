# nuPlan's IDM agents (closed_loop_reactive_agents)
name: reactive
config:
  target_velocity: 10.0  # [m/s] fallback where the lane has no limit
  min_gap: 1.0  # [m]
  headway: 1.5  # [s]
  accel_max: 1.0  # [m/s^2]
  decel_max: 2.0  # [m/s^2]
  radius: 100.0  # [m] agents farther from the ego are removed
