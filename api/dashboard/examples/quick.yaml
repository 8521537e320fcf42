# A quick ABSMC tuning job (a few seconds here, ~10 s through the service): paper-30m, 1500 simulations.
# For demos (`tuner demo`) and tests. Every field not given takes its documented default.
name: quick
controller: absmc
scenarios: [paper-30m]
budget:
  max_simulations: 1500
  max_wall_s: 60
seed: 0
