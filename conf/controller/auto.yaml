# the planner's own controller: command_replay for SAH-Drive and its ablations (SAH's scripts), two_stage otherwise
name: auto
