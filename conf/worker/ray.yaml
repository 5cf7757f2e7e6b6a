# Ray (optional extra: pip install '.[ray]', or make test-ray). address: null starts a fresh local Ray on this
# machine; ray://HOST:10001 (Ray Client) or HOST:6379 (GCS, from a cluster node) joins an existing cluster,
# auto the one this machine runs
name: ray
address: null
connect_timeout_s: 10  # an address where nothing answers within this is a one-line error
num_cpus: null  # local Ray only: CPUs it may use (default: all)
dashboard: false  # local Ray only: start the Ray dashboard too
