"""Acceptance (issue 17, criterion 1): the servo and sensor dynamics of spec section 14 (second-order
spool, pressure transducer lag, encoder latency) in the compiled rollout agree with the
independent reference, keep exact gradients exact, are structure, and are refused when bad."""


import numpy as np
import pytest

import tuner
from models.scenario import Scenario, preset, scenario_from_document
from tests.reference_model import simulate_reference
from tests.tuner import reference_checks
from tests.tuner.central_differences import check_gradients
from tuner.rollout import model_key

GAINS = tuner.PAPER_EXPERIMENT_GAINS
FIELDS = {
    "spool": {"valve": {"natural_frequency_hz": 110.0, "damping_ratio": 0.5}},
    "lag": {"sensors": {"pressure_lag_s": 0.001}},
    "latency": {"sensors": {"encoder_latency_samples": 2}},
    "all": {"valve": {"natural_frequency_hz": 120.0}, "sensors": {"pressure_lag_s": 0.0005, "encoder_latency_samples": 1}},
}


def with_fields(base: str, name: str) -> dict:
    return reference_checks.with_fields(base, name, FIELDS[name])


@pytest.mark.parametrize("name", list(FIELDS))
def test_section_14_matches_reference(name, tmp_path, capsys):
    reference_checks.assert_cli_matches_reference(with_fields("rig-30m", name), GAINS, tmp_path, capsys)


def test_section_14_trajectories_match_reference_sample_by_sample():
    doc = with_fields("paper-30m", "all")
    ours = tuner.simulate(doc, GAINS, substeps=4)
    ref = simulate_reference(doc, GAINS, substeps=4)
    # Over the move (k < 6000); at rest a last-bit difference can flip one encoder count later.
    move = slice(0, 6000)
    assert np.max(np.abs(ours.phi_deg - ref["phi_deg"])[move]) < 1e-8
    assert np.max(np.abs(ours.u - ref["u"])[move]) < 1e-10
    # What the controller read: the latency-shifted encoder angle and the lagged pressure.
    assert np.max(np.abs(ours.signals["x1m"] / 0.3 * 180 / np.pi - ref["angle_meas_deg"])[move]) < 1e-9
    assert np.max(np.abs(ours.signals["x3m"] - ref["pressure_meas_mpa"])[move]) < 1e-9


def test_absent_fields_are_off_and_out_of_the_document():
    rig = preset("rig-30m")
    doc = rig.document()
    assert "natural_frequency_hz" not in doc["valve"] and "damping_ratio" not in doc["valve"]
    assert "pressure_lag_s" not in doc["sensors"] and "encoder_latency_samples" not in doc["sensors"]
    explicit = scenario_from_document({**doc, "valve": {**doc["valve"], "damping_ratio": 0.7},
                                       "sensors": {**doc["sensors"], "pressure_lag_s": 0, "encoder_latency_samples": 0}})
    assert explicit.document() == doc
    assert model_key(explicit, "absmc") == model_key(rig, "absmc")


def test_fields_are_structure():
    keys = {n: model_key(Scenario.model_validate(with_fields("rig-30m", n)), "absmc") for n in FIELDS}
    assert keys["spool"].plant.second_order and keys["spool"].plant.n_states == 5
    assert keys["lag"].sensors.pressure_lag and not keys["lag"].plant.second_order
    assert keys["latency"].sensors.latency_samples == 2
    assert len(set(keys.values())) == 4 and model_key(preset("rig-30m"), "absmc") not in keys.values()


@pytest.mark.parametrize(
    ("block", "field", "value"),
    [("valve", "natural_frequency_hz", 0), ("valve", "natural_frequency_hz", -5), ("valve", "damping_ratio", 0),
     ("valve", "natural_frequency_hz", True), ("sensors", "pressure_lag_s", -1e-3),
     ("sensors", "encoder_latency_samples", 6), ("sensors", "encoder_latency_samples", 1.5),
     ("sensors", "encoder_latency_samples", -1)],
)
def test_bad_values_are_refused_naming_the_field(block, field, value, tmp_path, capsys):
    reference_checks.assert_bad_field_refused(block, field, value, tmp_path, capsys)


def test_section_14_gradients_match_central_differences():
    """All three fields on, on paper-30m; encoder and pressure noise off: the quantiser is
    piecewise constant, and with the noise (or with rig-30m's stick-slip) the lag's and the
    latency's less damped loop makes rmse(g) so rough that differences at h = 1e-4 do not resolve
    its slope; they approach the exact one as h -> 1e-6 (measured; docs/simulation.md)."""
    doc = with_fields("paper-30m", "all")
    doc["sensors"]["encoder_resolution_deg"] = 0.0
    doc["sensors"]["pressure_noise_mpa"] = 0.0
    sc = Scenario.model_validate(doc)
    gains = dict(GAINS, tau2=10.0, tau3=1e4, tau4=0.1)
    checked = check_gradients(sc, gains)
    assert checked >= 6  # rmse and max: the gains that move them (the final angle: ~0 next to 95 deg)
