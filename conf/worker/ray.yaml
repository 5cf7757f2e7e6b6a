# Ray (optional extra: pip install '.[ray]'); connects to address, or starts a local Ray when null
name: ray
address: null
num_cpus: null
