# Acceptance job 1: tune the nine ABSMC gains on paper-30m alone, minimising the tracking RMSE
# under the hard constraints (Q positive definite, max angle <= 95.2 deg, final angle in
# [94.8, 95.2] deg, no divergence). Default budget: 4000 simulations or 120 s, whichever first.
# Beware (spec section 10): gains tuned on one scenario alone are not robust; see robust.yaml.
name: paper-30m
controller: absmc
scenarios: [paper-30m]
aggregation: {kind: mean}
budget:
  max_simulations: 4000
  max_wall_s: 120
strategy:
  global: cmaes      # CMA-ES on the feasibility-penalised objective, IPOP restarts
  local: slsqp       # then SLSQP on the exact CasADi gradients
  local_fraction: 0.1
  batch_size: 16
seed: 0
