name: sequential
threads: 1  # torch threads in this process (on a busy machine more threads are slower, not faster)
