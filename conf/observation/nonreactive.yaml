# agents replay their log (nuPlan's closed_loop_nonreactive_agents)
name: nonreactive
