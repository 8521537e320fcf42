"""Acceptance: the default RK4 substep count is converged (within 0.5 % of 4x the count)."""

import pytest

import tuner
from tuner.rollout import DEFAULT_SUBSTEPS


@pytest.mark.parametrize("name", ["paper-30m", "paper-50m", "paper-ideal"])
@pytest.mark.parametrize("gains", [tuner.PAPER_EXPERIMENT_GAINS, tuner.PAPER_SIMULATION_GAINS], ids=["exp", "sim"])
def test_default_substeps_converged(name, gains):
    base = tuner.simulate(name, gains, substeps=DEFAULT_SUBSTEPS).metrics["rmse_deg"]
    fine = tuner.simulate(name, gains, substeps=4 * DEFAULT_SUBSTEPS).metrics["rmse_deg"]
    assert base == pytest.approx(fine, rel=5e-3)


# A gain set the robust search found (examples/robust.yaml): tuned optima must be converged too,
# or the tuner would be exploiting integration error.
TUNED = {'k1': 358.26, 'k2': 122.124, 'k3': 144.115, 'c1': 6.6019, 'c2': 44.3074, 'tau2': 0.355188, 'tau3': 134324.0, 'tau4': 242.113, 'b': 117.743, 'eta': 0.0, 'phi_b': 1.0}


@pytest.mark.parametrize("name", ["paper-30m", "paper-50m", "paper-ideal"])
def test_tuned_gains_converged(name):
    base = tuner.simulate(name, TUNED, substeps=DEFAULT_SUBSTEPS).metrics["rmse_deg"]
    fine = tuner.simulate(name, TUNED, substeps=4 * DEFAULT_SUBSTEPS).metrics["rmse_deg"]
    assert base == pytest.approx(fine, rel=5e-3)
