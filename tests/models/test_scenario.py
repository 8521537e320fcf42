import json

import pytest
import yaml

from models.errors import InvalidInput, NotFound
from models.scenario import PRESET_NAMES, Scenario, load_scenario, preset, scenario_from_document


def test_presets_follow_the_spec():
    assert set(PRESET_NAMES) == {"paper-30m", "paper-50m", "paper-ideal", "rig-30m"}
    s30, s50, ideal = preset("paper-30m"), preset("paper-50m"), preset("paper-ideal")
    assert s30.n_samples == 8000
    loads50 = {t.kind: t for t in s50.load}
    assert loads50["decaying"].force_n == 13300 and loads50["sine"].amplitude_n == 2000
    assert ideal.valve.time_constant_s == 0 and not ideal.valve.pressure_flow_nonlinearity
    assert ideal.valve.rated_flow_m3_per_s == s30.valve.rated_flow_m3_per_s
    assert ideal.sensors.encoder_resolution_deg == 0 and ideal.truth_factors.leakage == 1.0


def test_spec_example_document_round_trips():
    doc = preset("paper-30m").document()
    assert scenario_from_document(json.loads(json.dumps(doc))) == preset("paper-30m")


@pytest.mark.parametrize(
    ("doc", "field"),
    [
        ({"bogus": 1}, "bogus"),
        ({"nominal": {"mass_kg": -1}}, "nominal.mass_kg"),
        ({"nominal": {"mass_kg": float("nan")}}, "nominal.mass_kg"),
        ({"load": [{"kind": "step", "force_n": 1, "time_s": 1, "extra": 2}]}, "load.0.extra"),
        ({"load": [{"kind": "gravity"}, {"kind": "sine", "frequency_hz": -1}]}, "load.1.frequency_hz"),
        ({"load": [{"kind": "wind"}]}, "load.0"),
        ({"sensors": {"noise_seed": -3}}, "sensors.noise_seed"),
        ({"duration_s": 8.0005}, "duration_s"),
        ({"friction": {"coulomb_n": 500, "static_n": 400}}, "friction.static_n"),
        ({"friction": {"coulomb_n": -1}}, "friction.coulomb_n"),
        ({"friction": {"static_n": -1}}, "friction.static_n"),
        ({"friction": {"smoothing_velocity_m_per_s": 0}}, "friction.smoothing_velocity_m_per_s"),
        ({"valve": {"deadband_fraction": 0.25}}, "valve.deadband_fraction"),
        ({"valve": {"deadband_fraction": -0.01}}, "valve.deadband_fraction"),
        ({"valve": {"deadband_smoothing_fraction": 0}}, "valve.deadband_smoothing_fraction"),
        ({"control_delay_samples": 6}, "control_delay_samples"),
        ({"control_delay_samples": -1}, "control_delay_samples"),
        ({"control_delay_samples": 1.5}, "control_delay_samples"),
        ({"control_delay_samples": "1"}, "control_delay_samples"),
        # JSON booleans are not numbers (pydantic's lax mode would read false as 0.0)
        ({"friction": {"static_n": False}}, "friction.static_n"),
        ({"duration_s": True}, "duration_s"),
        ({"load": [{"kind": "constant", "force_n": True}]}, "load.0.force_n"),
        ({"sensors": {"noise_seed": True}}, "sensors.noise_seed"),
        ({"valve": {"pressure_flow_nonlinearity": 0}}, "valve.pressure_flow_nonlinearity"),
        ({"control_delay_samples": True}, "control_delay_samples"),
        # a grid that overflows a float is out of range, not an OverflowError
        ({"duration_s": 1e308, "sample_time_s": 1e-5}, "duration_s"),
    ],
)
def test_bad_fields_are_named(doc, field):
    with pytest.raises(InvalidInput) as exc:
        scenario_from_document(doc)
    assert exc.value.field.startswith(field), exc.value


def test_yaml_and_json_files(tmp_path):
    doc = preset("paper-50m").document()
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(doc))
    (tmp_path / "s.json").write_text(json.dumps(doc))
    assert load_scenario(tmp_path / "s.yaml") == load_scenario(str(tmp_path / "s.json")) == preset("paper-50m")
    with pytest.raises(NotFound):
        load_scenario("no-such-preset")


def test_rig_preset_and_absent_rig_effects():
    rig, s30 = preset("rig-30m"), preset("paper-30m")
    assert rig.friction.coulomb_n == 400 and rig.friction.static_n == 600
    assert rig.friction.stribeck_velocity_m_per_s == 0.005 and rig.friction.smoothing_velocity_m_per_s == 5e-4
    assert rig.valve.deadband_fraction == 0.02 and rig.control_delay_samples == 1
    assert rig.model_copy(update={"name": "paper-30m", "friction": s30.friction, "valve": s30.valve,
                                  "control_delay_samples": 0}) == s30
    # Absent = off: documents without rig effects carry none of their fields (hashes unchanged).
    doc = s30.document()
    assert "friction" not in doc and "control_delay_samples" not in doc
    assert set(doc["valve"]) == {"rated_flow_m3_per_s", "time_constant_s", "pressure_flow_nonlinearity"}
    rdoc = rig.document()
    assert rdoc["control_delay_samples"] == 1 and rdoc["valve"]["deadband_fraction"] == 0.02
    assert scenario_from_document(json.loads(json.dumps(rdoc))) == rig


def test_a_calibration_result_stands_for_its_fitted_scenario(tmp_path) -> None:
    fitted = load_scenario("rig-30m").document() | {"name": "fitted"}
    fitted["truth_factors"] = fitted["truth_factors"] | {"bulk_modulus": 0.7}
    result = {"schema": "calibration/v1", "scenario": fitted, "parameters": {}}
    path = tmp_path / "calibrated.json"
    path.write_text(json.dumps(result))
    for source in (result, str(path)):
        sc = load_scenario(source)
        assert sc.name == "fitted" and sc.truth_factors.bulk_modulus == 0.7
    broken = {"schema": "calibration/v1", "scenario": fitted | {"duration_s": -1}}
    with pytest.raises(InvalidInput, match=r"scenario\.duration_s"):
        load_scenario(broken)


def test_bool_refusing_numbers_keep_their_json_schema_constraints():
    # the booleans check must not turn `gt`/`ge` into unknown keys of the OpenAPI document
    text = json.dumps(Scenario.model_json_schema())
    assert not any(f'"{k}":' in text for k in ("gt", "ge", "lt", "le"))
    lever = Scenario.model_json_schema()["$defs"]["Kinematics"]["properties"]["lever_arm_m"]
    assert lever["exclusiveMinimum"] == 0 and lever["type"] == "number"
