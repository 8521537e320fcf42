# A robust ABSMC tuning for a real rig (issue 8, spec section 12): seal friction, an overlapped
# valve spool and a controller whose command reaches the valve a sample or two late.
# Tuned on rig-30m, on rig-30m with a 2-sample delay and a critically lapped spool (the corner of
# the variations where a stiff loop limit-cycles: no dead band absorbs the switching term), and
# on seeded variations of everything a rig gets wrong: the control delay (0-2 samples), the
# friction (0-2x rig-30m's forces), the valve dead band (0-3 %), the truth factors, the spool
# time constant, the loads (up to the paper-50m impact, 13300/8000 = 1.66x) and the sensors.
# The ABSMC's optional boundary-layer switching term (spec section 7, eta and phi_b) is searched
# too: without integral action the cover otherwise rests where the command no longer clears the
# dead band against the stiction (~0.01 deg off on rig-30m). `worst` aggregation, the valve-wear
# bound u_tv <= 0.3 m^3/s and a 0.03 deg margin kept to the 95.2 deg limit. Validated on 40
# Monte-Carlo draws it never tuned on (another seed) and on a harsher case it never saw:
# paper-50m loads with a 2-sample delay, 1.5x friction and a 3 % dead band.
name: rig
controller: absmc
scenarios:
  - rig-30m
  - name: rig-30m-delay2-lapped   # rig-30m with a 2-sample delay and no dead band
    friction: {coulomb_n: 400, static_n: 600, stribeck_velocity_m_per_s: 0.005, smoothing_velocity_m_per_s: 5.0e-4}
    truth_factors: {viscous_damping: 1.3, bulk_modulus: 0.8, leakage: 2.0, mass: 1.0}
    control_delay_samples: 2
variations:                    # tuned on, beside the two above
  base: rig-30m
  draws: 16
  seed: 2026
  truth_factors: {low: 0.7, high: 1.3}
  valve_time_constant_s: {low: 0.003, high: 0.008}
  load_scale: {low: 0.7, high: 1.7}
  encoder_resolution_deg: {low: 0.0027, high: 0.01}
  pressure_noise_mpa: {low: 0.005, high: 0.02}
  friction_scale: {low: 0.0, high: 2.0}
  deadband_fraction: {low: 0.0, high: 0.03}
  control_delay_samples: [0, 1, 2]
aggregation: {kind: worst}
bounds:                        # the optional switching term -eta sat(s/phi_b)/th5 (eta = 0: the paper's law)
  eta: {low: 1, high: 1000, allow_zero: true}
  phi_b: {low: 0.01, high: 10}
constraints:
  u_tv_max: 0.3
  angle_margin_deg: 0.03
validation:
  scenarios:
    - name: rig-50m-harsh      # never tuned on: paper-50m loads, 2-sample delay, 1.5x friction, 3 % dead band
      load:
        - {kind: gravity, net_mass_kg: 304.3, cg_distance_m: 0.5}
        - {kind: drag, coefficient_n_m_s2: 200}
        - {kind: decaying, force_n: 13300, time_constant_s: 0.3}
        - {kind: sine, amplitude_n: 2000, frequency_hz: 0.5, phase_rad: 0}
      friction: {coulomb_n: 600, static_n: 900, stribeck_velocity_m_per_s: 0.005, smoothing_velocity_m_per_s: 5.0e-4}
      valve: {deadband_fraction: 0.03}
      control_delay_samples: 2
  monte_carlo:
    base: rig-30m
    draws: 40
    seed: 7
    truth_factors: {low: 0.7, high: 1.3}
    valve_time_constant_s: {low: 0.003, high: 0.008}
    load_scale: {low: 0.7, high: 1.7}
    encoder_resolution_deg: {low: 0.0027, high: 0.01}
    pressure_noise_mpa: {low: 0.005, high: 0.02}
    friction_scale: {low: 0.0, high: 2.0}
    deadband_fraction: {low: 0.0, high: 0.03}
    control_delay_samples: [0, 1, 2]
budget:
  max_simulations: 85000       # 18 scenarios per candidate: ~4700 candidates
  max_wall_s: 420              # the search; with compiling and validation the command stays within 10 min here
strategy: {global: cmaes, local: slsqp, local_fraction: 0.05, batch_size: 16}
seed: 0
