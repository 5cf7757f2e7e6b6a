# interPlan's IDM agents with behaviours (assertive / cautious / mixed) and triggered pedestrians
name: interplan
config:
  target_velocity: 10.0
  min_gap: 1.0
  headway: 1.5
  accel_max: 1.0
  decel_max: 2.0
  radius: 100.0
default_behavior: assertive  # interPlan's IDM_agents_behavior for scenarios without a letter (the special types)
