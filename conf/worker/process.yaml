# process pool on the available cores, one torch thread per worker
name: process
workers: null  # default: the available cores
