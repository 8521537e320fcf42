# A rig campaign (README, step 3): `cp -r examples/campaign out/campaign && tuner campaign out/campaign -o out/campaign-gains.json`
# runs/ holds three 8 s runs logged with the paper's experimental ABSMC gains (moves to 95 deg in
# 6 s, 70 deg in 4 s, 85 deg in 5 s) on a simulated rig the model family does not describe: an
# ~80 Hz second-order spool, a 0.5 ms pressure transducer lag, seal friction, a 1 % dead band and
# a 2-sample delay, plus what no scenario holds: the supply sagging with the flow drawn and the
# oil's damping and leakage drifting over the run (the tests' rig `spool80-sag-drift`,
# tests/rigs.py). Each round calibrates on every run in runs/, chooses the model structure on runs
# it did not fit, tunes gains it can call safe and writes rounds/N/ (report.md first).
base: rig-30m          # the rig before calibration: a preset, a scenario file or a document
# reference: {kind: quintic, start_deg: 0, target_deg: 95, move_time_s: 6}   # the move to tune for (default: the base's)
# holdout: [run-2.csv]  # scored, never fitted (default: leave-one-run-out)
# tuning: {constraints: {u_tv_max: 0.2}}   # a job-spec fragment merged over the campaign's defaults
