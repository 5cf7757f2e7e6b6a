# the oracle: returns the expert log (a sanity check of the simulator and the metrics)
name: log_replay
horizon_s: 8.0
