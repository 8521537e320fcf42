"""The supply and direction effects of docs/model.md (direction-dependent flow gain, supply sag
with the flow drawn, damping and leakage drift over a run): in the compiled rollout they agree
with the tests' independent reference, keep exact gradients exact, are structure (absent: every
existing document simulates as before), are refused when bad, and a calibration that fits them
finds them on runs made with them."""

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
FIELDS: dict[str, dict[str, dict[str, float]]] = {
    "flow": {"valve": {"opening_flow_factor": 1.1, "closing_flow_factor": 0.75}},
    "opening-only": {"valve": {"opening_flow_factor": 0.85}},
    "sag": {"valve": {"supply_sag_fraction": 0.3}},
    "drift": {"truth_factors": {"viscous_damping_rate_per_s": -0.05, "leakage_rate_per_s": 0.1}},
    "all": {"valve": {"opening_flow_factor": 1.2, "closing_flow_factor": 0.9, "supply_sag_fraction": 0.25},
            "truth_factors": {"leakage_rate_per_s": 0.08}},
}


def with_fields(base: str, name: str) -> dict[str, Any]:
    return reference_checks.with_fields(base, name, FIELDS[name])


@pytest.mark.parametrize("name", [n for n in FIELDS if n != "opening-only"])
def test_effects_match_the_reference(name: str, tmp_path: Any, capsys: Any) -> None:
    reference_checks.assert_cli_matches_reference(with_fields("rig-30m", name), GAINS, tmp_path, capsys)


def test_effects_match_the_reference_sample_by_sample() -> None:
    doc = with_fields("paper-30m", "all")
    ours = tuner.simulate(doc, GAINS, substeps=4)
    ref = simulate_reference(doc, GAINS, substeps=4)
    move = slice(0, 6000)  # at rest a last-bit difference can flip one encoder count later
    assert np.max(np.abs(ours.phi_deg - ref["phi_deg"])[move]) < 1e-8
    assert np.max(np.abs(ours.u - ref["u"])[move]) < 1e-10


def test_absent_fields_are_off_and_out_of_the_document() -> None:
    rig = preset("rig-30m")
    doc = rig.document()
    for f in ("opening_flow_factor", "closing_flow_factor", "supply_sag_fraction"):
        assert f not in doc["valve"]
    assert "viscous_damping_rate_per_s" not in doc["truth_factors"] and "leakage_rate_per_s" not in doc["truth_factors"]
    key = model_key(rig, "absmc")
    assert not (key.plant.flow_factors or key.plant.supply_sag or key.plant.drift)
    # Given at their neutral values they are on (structure), and simulate as without them.
    neutral = scenario_from_document({**doc, "valve": {**doc["valve"], "opening_flow_factor": 1.0,
                                                         "supply_sag_fraction": 0.0},
                                      "truth_factors": {**doc["truth_factors"], "leakage_rate_per_s": 0.0}})
    nk = model_key(neutral, "absmc")
    assert nk.plant.flow_factors and nk.plant.supply_sag and nk.plant.drift and nk != key
    a = tuner.simulate(rig, GAINS, substeps=2).metrics["rmse_deg"]
    b = tuner.simulate(neutral, GAINS, substeps=2).metrics["rmse_deg"]
    assert b == pytest.approx(a, rel=1e-9)


def test_fields_are_structure() -> None:
    keys = {n: model_key(Scenario.model_validate(with_fields("rig-30m", n)), "absmc") for n in FIELDS}
    assert keys["flow"].plant.flow_factors and not keys["flow"].plant.supply_sag
    assert keys["sag"].plant.supply_sag and not keys["sag"].plant.drift
    assert keys["drift"].plant.drift and keys["drift"].plant.n_states == 4
    assert keys["flow"] == keys["opening-only"]  # the values are parameters, not structure
    assert len(set(keys.values())) == 4


@pytest.mark.parametrize(
    ("block", "field", "value"),
    [("valve", "opening_flow_factor", 0), ("valve", "closing_flow_factor", -1), ("valve", "opening_flow_factor", True),
     ("valve", "supply_sag_fraction", 1.5), ("valve", "supply_sag_fraction", -0.1),
     ("truth_factors", "viscous_damping_rate_per_s", -0.2),  # 1 - 0.2 * 8 s < 0: the damping would turn negative
     ("truth_factors", "leakage_rate_per_s", "fast")],
)
def test_bad_values_are_refused_naming_the_field(block: str, field: str, value: Any, tmp_path: Any,
                                                 capsys: Any) -> None:
    reference_checks.assert_bad_field_refused(block, field, value, tmp_path, capsys)


def test_gradients_match_central_differences() -> None:
    """Every effect on, on paper-30m; encoder and pressure noise off (the quantiser is piecewise
    constant: differences at h = 1e-4 would not resolve the slope)."""
    doc = with_fields("paper-30m", "all")
    doc["truth_factors"]["viscous_damping_rate_per_s"] = -0.03
    doc["sensors"]["encoder_resolution_deg"] = 0.0
    doc["sensors"]["pressure_noise_mpa"] = 0.0
    gains = dict(GAINS, tau2=10.0, tau3=1e4, tau4=0.1)
    assert check_gradients(Scenario.model_validate(doc), gains) >= 6


# -- calibration -----------------------------------------------------------------------------------

def truth() -> dict[str, Any]:
    doc = preset("rig-30m").document()
    doc["name"] = "truth-supply"
    doc["valve"].update({"opening_flow_factor": 1.12, "closing_flow_factor": 0.8, "supply_sag_fraction": 0.2})
    doc["truth_factors"].update({"viscous_damping_rate_per_s": -0.04, "leakage_rate_per_s": 0.1})
    return doc


RUNS = {"a.csv": ((95, 6), PAPER_EXPERIMENT_GAINS, 1), "b.csv": ((70, 4), PAPER_EXPERIMENT_GAINS, 2),
        "c.csv": ((85, 5), PAPER_SIMULATION_GAINS, 3)}


def logged(name: str) -> str:
    """A run of the truth as a rig logs it, made by the independent reference simulator."""
    (target, move), gains, seed = RUNS[name]
    doc = truth()
    doc["reference"] = {"kind": "quintic", "start_deg": 0, "target_deg": target, "move_time_s": move}
    doc["sensors"]["noise_seed"] = seed
    res = simulate_reference(doc, gains, substeps=8)
    return format_recording(res["t"], res["u"], res["angle_meas_deg"], res["pressure_meas_mpa"])


def test_calibration_finds_the_supply_and_direction_effects() -> None:
    """Fitted on a base without them (they start at their neutral values): the flow factors
    within 2 %, the sag within 0.03, the drift rates within 0.01/s, the held-out replay within
    0.025 deg; without them the same run replays degrees off."""
    texts = {n: logged(n) for n in RUNS}
    spec = {"base": "rig-30m", "runs": ["a.csv", "b.csv"], "holdout": ["c.csv"], "starts": 1,
            "parameters": {"valve.opening_flow_factor": {"low": 0.5, "high": 1.6},
                           "valve.closing_flow_factor": {"low": 0.5, "high": 1.6},
                           "valve.supply_sag_fraction": {"low": 0.0, "high": 0.6},
                           "truth_factors.viscous_damping_rate_per_s": {"low": -0.08, "high": 0.1},
                           "truth_factors.leakage_rate_per_s": {"low": -0.08, "high": 0.25}}}
    out = run_calibration(spec, texts)
    p = {k: v["estimate"] for k, v in out["parameters"].items()}
    assert p["valve.opening_flow_factor"] == pytest.approx(1.12, rel=0.02)
    assert p["valve.closing_flow_factor"] == pytest.approx(0.8, rel=0.02)
    assert p["valve.supply_sag_fraction"] == pytest.approx(0.2, abs=0.03)
    assert p["truth_factors.viscous_damping_rate_per_s"] == pytest.approx(-0.04, abs=0.01)
    assert p["truth_factors.leakage_rate_per_s"] == pytest.approx(0.1, abs=0.01)
    # The held-out run (other gains, not fitted) replays 30x closer than without the effects; the
    # estimates' last per cent still drift an 8 s open-loop replay by ~0.015 deg (measured).
    assert out["holdout"]["c.csv"]["angle_rmse_deg"] <= 0.025
    fitted = load_scenario(out["scenario"])
    assert fitted.valve.flow_factors and fitted.truth_factors.drifts
    # The base (the same plant without the effects) replays the held-out run degrees off.
    run = parse_recording(texts["c.csv"], "c.csv", 0.001)
    assert replay_recording(preset("rig-30m"), run).metrics["angle_rmse_deg"] > 0.75
