# test14-hard split: per type the scenarios of test14-hard-pool that PDM-Closed scores worst.
# The mined list ships with sah (sah_cli/data/test14_hard.json); only its scenarios are generated.
# Re-mine it (about 45 min on 2 cores): sah scenarios --split test14-hard --mine
name: test14-hard
per_type: 20  # use at most N of the listed scenarios per type
limit: null  # use only the first N scenarios
types: null  # only these scenario types (default: the 14 nuPlan types)
list: null  # the mined list to read (and, with mine=true, write); default: the shipped one
pool_per_type: 100  # mining: candidate scenarios per type (the test14-hard-pool size)
keep_per_type: 20  # mining: scenarios kept per type (the worst PDM-Closed scores)
