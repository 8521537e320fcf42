"""Acceptance (issue 8): the rig effects of spec section 12 (seal friction, valve dead band,
control delay) in the compiled rollout agree with the independent reference, keep exact
gradients exact, and keep the substep rule; scenarios without them are untouched."""

import json

import numpy as np
import pytest

import tuner
from models.scenario import Scenario, preset
from tests.reference_model import PRESETS, simulate_reference
from tests.tuner.central_differences import check_gradients
from tuner.cli import main
from tuner.rollout import DEFAULT_SUBSTEPS, model_key

GAINS = tuner.PAPER_EXPERIMENT_GAINS


def _alone(effect: str) -> Scenario:
    """`paper-30m` with one rig effect of `rig-30m` alone."""
    rig, s30 = preset("rig-30m"), preset("paper-30m")
    update = {
        "friction": {"friction": rig.friction},
        "deadband": {"valve": rig.valve},
        "delay": {"control_delay_samples": rig.control_delay_samples},
    }[effect]
    return s30.model_copy(update={"name": f"paper-30m-{effect}", **update})


SCENARIOS = {"rig-30m": preset("rig-30m"), **{e: _alone(e) for e in ("friction", "deadband", "delay")}}


def test_reference_rig_preset_is_the_products():
    ours, theirs = preset("rig-30m").document(), PRESETS["rig-30m"]
    assert {k: float(v) for k, v in theirs["friction"].items()} == ours["friction"]
    assert theirs["valve"]["deadband_fraction"] == ours["valve"]["deadband_fraction"]
    assert theirs["control_delay_samples"] == ours["control_delay_samples"]


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_rig_effects_match_reference(name, tmp_path, capsys):
    sc = SCENARIOS[name]
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(sc.document()))
    # the user's command, at the reference's substeps (the two implementations side by side)
    assert main(["simulate", "--scenario", str(path), "--json", "--substeps", str(DEFAULT_SUBSTEPS)]) == 0
    ours = json.loads(capsys.readouterr().out)["metrics"]
    ref = simulate_reference(sc.document(), GAINS, substeps=DEFAULT_SUBSTEPS)["metrics"]
    assert not ours["diverged"] and not ref["diverged"]
    assert ours["rmse_deg"] == pytest.approx(ref["rmse_deg"], rel=5e-3)
    assert abs(ours["max_deg"] - ref["max_deg"]) <= 0.002
    assert ours["u_tv"] == pytest.approx(ref["u_tv"], rel=5e-3)
    # Each effect moves the result measurably away from paper-30m (the effect is really on).
    base = tuner.simulate("paper-30m", GAINS, substeps=DEFAULT_SUBSTEPS).metrics["rmse_deg"]
    assert abs(ours["rmse_deg"] / base - 1) > 0.02


def test_rig_trajectories_match_reference_sample_by_sample():
    sc = preset("rig-30m")
    ours = tuner.simulate(sc, GAINS, substeps=DEFAULT_SUBSTEPS)
    ref = simulate_reference(sc.document(), GAINS, substeps=DEFAULT_SUBSTEPS)
    assert np.max(np.abs(ours.phi_deg - ref["phi_deg"])) < 1e-4
    assert np.max(np.abs(ours.u - ref["u"])) < 1e-7


def test_delay_and_effects_are_structure():
    keys = {e: model_key(sc, "absmc") for e, sc in SCENARIOS.items()}
    assert keys["delay"].plant.delay_samples == 1 and keys["rig-30m"].plant.delay_samples == 1
    assert keys["friction"].plant.friction and not keys["friction"].plant.deadband
    assert keys["deadband"].plant.deadband and not keys["deadband"].plant.friction
    assert len(set(keys.values())) == 4 and model_key(preset("paper-30m"), "absmc") not in keys.values()


def test_rig_gradients_match_central_differences():
    """All three effects on (encoder off: the quantiser is piecewise constant)."""
    rig = preset("rig-30m")
    sc = rig.model_copy(update={"sensors": rig.sensors.model_copy(update={"encoder_resolution_deg": 0.0})})
    gains = dict(GAINS, tau2=10.0, tau3=1e4, tau4=0.1)
    checked = check_gradients(sc, gains)
    assert checked >= 12


@pytest.mark.parametrize("gains", [tuner.PAPER_EXPERIMENT_GAINS, tuner.PAPER_SIMULATION_GAINS], ids=["exp", "sim"])
def test_rig_substeps_converged(gains):
    base = tuner.simulate("rig-30m", gains, substeps=DEFAULT_SUBSTEPS).metrics["rmse_deg"]
    fine = tuner.simulate("rig-30m", gains, substeps=4 * DEFAULT_SUBSTEPS).metrics["rmse_deg"]
    assert base == pytest.approx(fine, rel=5e-3)
