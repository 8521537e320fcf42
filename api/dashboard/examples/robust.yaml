# Acceptance job 2: a robust ABSMC tuning (spec section 10). Tuned on paper-30m and paper-50m
# plus 6 seeded variations of the plant, valve, loads and sensors, with `worst` aggregation,
# the valve-wear bound u_tv <= 0.3 m^3/s and a 0.02 deg margin kept to the 95.2 deg limit.
# Validated on 50 Monte-Carlo draws it never tuned on (a different seed); the gain set reports
# the fraction of draws on which every hard constraint holds.
name: robust
controller: absmc
scenarios: [paper-30m, paper-50m]
variations:              # tuned on, beside the two presets
  base: paper-30m
  draws: 6
  seed: 2024
  truth_factors: {low: 0.7, high: 1.3}
  valve_time_constant_s: {low: 0.003, high: 0.008}
  load_scale: {low: 0.7, high: 1.3}
  encoder_resolution_deg: {low: 0.0027, high: 0.01}
  pressure_noise_mpa: {low: 0.005, high: 0.02}
aggregation: {kind: worst}
constraints:
  u_tv_max: 0.3
  angle_margin_deg: 0.02
validation:
  monte_carlo:
    base: paper-30m
    draws: 50
    seed: 7
    truth_factors: {low: 0.7, high: 1.3}
    valve_time_constant_s: {low: 0.003, high: 0.008}
    load_scale: {low: 0.7, high: 1.3}
    encoder_resolution_deg: {low: 0.0027, high: 0.01}
    pressure_noise_mpa: {low: 0.005, high: 0.02}
budget:
  max_simulations: 40000   # 8 scenarios per candidate: ~5000 candidates
  max_wall_s: 300
strategy: {global: cmaes, local: slsqp, local_fraction: 0.05, batch_size: 16}
seed: 0
