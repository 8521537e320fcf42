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

