# Calibrate the plant from recorded rig runs (docs/calibration.md): `tuner calibrate examples/calibrate.yaml -o out/calibrated.json --plot out/fit.png`
# The runs in examples/recordings/ were made with the simulator on a documented truth
# (examples/recordings/truth.json, made by `python -m bench.make_recordings`).
name: rig-calibrated
base: paper-30m                       # the model before calibration: a preset, a scenario file or document
runs: [recordings/fit-a.csv, recordings/fit-b.csv]   # fitted together (paths relative to this file)
holdout: [recordings/holdout.csv]     # replayed with the result, never fitted
parameters:                           # path into the scenario document -> bounds
  truth_factors.viscous_damping: {low: 0.5, high: 2.0}
  truth_factors.bulk_modulus: {low: 0.4, high: 2.0}
  truth_factors.mass: {low: 0.5, high: 2.0}
  truth_factors.leakage: {low: 0.2, high: 5.0, log: true}
  valve.time_constant_s: {low: 0.001, high: 0.02}
  valve.deadband_fraction: {low: 0.0, high: 0.05}
  friction.coulomb_n: {low: 0, high: 2000}
  friction.static_n: {low: 0, high: 3000}
  load[2].force_n: {low: 0, high: 20000}
  load[3].amplitude_n: {low: 0, high: 5000}
  control_delay_samples: {low: 0, high: 3}   # an integer: searched over 0..3
noise: {angle_deg: 0.0027, load_pressure_mpa: 0.01}
seed: 0
