"""Linkage play (docs/model.md, "Linkage play"): the cover sits across a gap from the piston, on
the side the load holds it. In the compiled rollout and the replay it agrees with the tests'
independent reference, keeps exact gradients exact, is structure (absent: every existing
document simulates as before), is refused when bad, and a calibration that fits it finds it on
runs made with it."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import tuner
from models.scenario import Scenario, load_scenario, preset, scenario_from_document
from tests.reference_model import simulate_reference
from tests.tuner import reference_checks
from tests.tuner.central_differences import check_gradients
from tuner.calibrate import replay_recording, run_calibration
from tuner.gains import PAPER_EXPERIMENT_GAINS, PAPER_SIMULATION_GAINS
from tuner.recordings import format_recording, parse_recording
from tuner.rollout import model_key

GAINS = tuner.PAPER_EXPERIMENT_GAINS


def with_play(base: str, gap_deg: float = 0.2, force_n: float = 150.0) -> dict[str, Any]:
    return reference_checks.with_fields(base, "play", {"kinematics": {"linkage_play_deg": gap_deg,
                                                                      "linkage_play_smoothing_force_n": force_n}})


def test_play_matches_the_reference(tmp_path: Any, capsys: Any) -> None:
    reference_checks.assert_cli_matches_reference(with_play("rig-30m"), GAINS, tmp_path, capsys)


def test_play_matches_the_reference_sample_by_sample() -> None:
    doc = with_play("paper-30m", 0.03)
    ours = tuner.simulate(doc, GAINS, substeps=4)
    ref = simulate_reference(doc, GAINS, substeps=4)
    move = slice(0, 6000)  # at rest a last-bit difference can flip one encoder count later
    assert np.max(np.abs(ours.phi_deg - ref["phi_deg"])[move]) < 1e-8
    assert np.max(np.abs(ours.u - ref["u"])[move]) < 1e-10
    # The cover is not the piston: at rest the load holds it half a gap below (0.015 deg here).
    plain = tuner.simulate("paper-30m", GAINS, substeps=4)
    assert ours.phi_deg[0] == pytest.approx(-0.015, abs=1e-3) and plain.phi_deg[0] == 0.0


def test_absent_play_is_off_and_out_of_the_document() -> None:
    rig = preset("rig-30m")
    doc = rig.document()
    assert "linkage_play_deg" not in doc["kinematics"] and "linkage_play_smoothing_force_n" not in doc["kinematics"]
    key = model_key(rig, "absmc")
    assert not key.plant.linkage_play
    # A gap of 0 is on (structure) and simulates as without it.
    neutral = scenario_from_document({**doc, "kinematics": {**doc["kinematics"], "linkage_play_deg": 0.0}})
    nk = model_key(neutral, "absmc")
    assert nk.plant.linkage_play and nk != key
    a = tuner.simulate(rig, GAINS, substeps=2).metrics["rmse_deg"]
    b = tuner.simulate(neutral, GAINS, substeps=2).metrics["rmse_deg"]
    assert b == pytest.approx(a, rel=1e-9)
    # The values are parameters, not structure.
    assert model_key(Scenario.model_validate(with_play("rig-30m", 0.05, 300.0)), "absmc") == \
        model_key(Scenario.model_validate(with_play("rig-30m")), "absmc")


@pytest.mark.parametrize(("field", "value"), [("linkage_play_deg", -0.01), ("linkage_play_deg", 6.0),
                                              ("linkage_play_deg", True), ("linkage_play_smoothing_force_n", 0)])
def test_bad_values_are_refused_naming_the_field(field: str, value: Any, tmp_path: Any, capsys: Any) -> None:
    reference_checks.assert_bad_field_refused("kinematics", field, value, tmp_path, capsys)


def test_gradients_match_central_differences() -> None:
    """Play on, on paper-30m; encoder and pressure noise off (the quantiser is piecewise
    constant: differences at h = 1e-4 would not resolve the slope)."""
    doc = with_play("paper-30m", 0.05, 300.0)
    doc["sensors"]["encoder_resolution_deg"] = 0.0
    doc["sensors"]["pressure_noise_mpa"] = 0.0
    gains = dict(GAINS, tau2=10.0, tau3=1e4, tau4=0.1)
    assert check_gradients(Scenario.model_validate(doc), gains) >= 6


# -- calibration -----------------------------------------------------------------------------------

GAP_DEG, FORCE_N = 0.03, 150.0
RUNS = {"a.csv": ((95, 6), PAPER_EXPERIMENT_GAINS, 1), "b.csv": ((70, 4), PAPER_EXPERIMENT_GAINS, 2),
        "c.csv": ((85, 5), PAPER_SIMULATION_GAINS, 3)}


def logged(name: str) -> str:
    """A run of rig-30m with play as a rig logs it, made by the independent reference simulator."""
    (target, move), gains, seed = RUNS[name]
    doc = with_play("rig-30m", GAP_DEG, FORCE_N)
    doc["reference"] = {"kind": "quintic", "start_deg": 0, "target_deg": target, "move_time_s": move}
    doc["sensors"]["noise_seed"] = seed
    res = simulate_reference(doc, gains, substeps=8)
    return format_recording(res["t"], res["u"], res["angle_meas_deg"], res["pressure_meas_mpa"])


def test_calibration_finds_the_play() -> None:
    """Fitted on a base without it (from a gap of 0): the gap within 10 %, the held-out replay at
    the encoder's floor; the base replays the same run with the play's offset."""
    texts = {n: logged(n) for n in RUNS}
    spec = {"base": "rig-30m", "runs": ["a.csv", "b.csv"], "holdout": ["c.csv"], "starts": 1,
            "parameters": {"kinematics.linkage_play_deg": {"low": 0.0, "high": 0.1},
                           "kinematics.linkage_play_smoothing_force_n": {"low": 20.0, "high": 2000.0, "log": True}}}
    out = run_calibration(spec, texts)
    p = {k: v["estimate"] for k, v in out["parameters"].items()}
    print(p, out["holdout"])
    assert p["kinematics.linkage_play_deg"] == pytest.approx(GAP_DEG, rel=0.1)
    assert out["holdout"]["c.csv"]["angle_rmse_deg"] <= 0.002
    fitted = load_scenario(out["scenario"])
    assert fitted.kinematics.play
    run = parse_recording(texts["c.csv"], "c.csv", 0.001)
    assert replay_recording(preset("rig-30m"), run).metrics["angle_rmse_deg"] > 3 * out["holdout"]["c.csv"]["angle_rmse_deg"]
