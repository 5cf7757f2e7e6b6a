# plays the planner's stored (acceleration, steering rate) commands (SAH-Drive's one-stage controller)
name: command_replay
