"""From measurement to gains: a tuning job on a calibration result's fitted scenario, with its
Monte-Carlo variations drawn from the fitted 95 % intervals."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from models.errors import InvalidInput
from tuner.calibrate import get_path, run_calibration
from tuner.jobspec import parse_job
from tuner.tune import run_tuning, tuning_scenarios
from tuner.variations import draw_scenarios

from .test_calibration import SMALL, runs_text


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    # The delay is left at rig-30m's (1 sample), so the calibrated scenario has rig-30m's model
    # structure, whose compiled rollout the suite shares (the delay search is tested elsewhere).
    spec = {**SMALL, "parameters": {k: v for k, v in SMALL["parameters"].items() if k != "control_delay_samples"}}
    result = run_calibration(spec, runs_text(rows=1000))
    path = tmp_path_factory.mktemp("cal") / "calibrated.json"
    path.write_text(json.dumps(result))
    return path, result


def test_variations_are_drawn_inside_the_fitted_intervals(calibrated: tuple[Path, dict[str, Any]]) -> None:
    path, result = calibrated
    spec = parse_job({"scenarios": [{"calibration": str(path)}],
                      "variations": {"from_calibration": str(path), "draws": 5, "seed": 3}})
    scenarios = tuning_scenarios(spec)
    assert len(scenarios) == 6
    assert scenarios[0].model_dump(mode="json") | {"name": ""} == _full(result["scenario"]) | {"name": ""}
    assert spec.variations is not None
    seeds = set()
    for sc in scenarios[1:]:
        doc = sc.model_dump(mode="json")
        for p, v in result["parameters"].items():
            lo, hi = v["ci95"]
            assert lo <= get_path(doc, p) <= hi, p
        assert sc.control_delay_samples == result["scenario"]["control_delay_samples"] == 1
        seeds.add(sc.sensors.noise_seed)
    assert len(seeds) == 5
    again = draw_scenarios(spec.variations, "variation")
    assert [s.document() for s in again] == [s.document() for s in scenarios[1:]]  # seeded


def _full(doc: dict[str, Any]) -> dict[str, Any]:
    from models.scenario import load_scenario

    return load_scenario(doc).model_dump(mode="json")


def test_calibration_references_are_validated(calibrated: tuple[Path, dict[str, Any]]) -> None:
    path, result = calibrated
    with pytest.raises(InvalidInput, match=r"^scenarios.0.calibration: calibration result not found"):
        parse_job({"scenarios": [{"calibration": "nope.json"}]})
    with pytest.raises(InvalidInput, match=r"^scenarios.0.calibration: the service does not read files"):
        parse_job({"scenarios": [{"calibration": str(path)}]}, allow_files=False)
    with pytest.raises(InvalidInput, match=r"^variations.from_calibration: not a calibration result"):
        parse_job({"variations": {"from_calibration": {"schema": "gainset/v1"}}})
    with pytest.raises(InvalidInput, match=r"^variations.truth_factors: not used with from_calibration"):
        parse_job({"variations": {"from_calibration": str(path), "truth_factors": {"low": 0.9, "high": 1.1}}})
    bad = json.loads(json.dumps(result))
    bad["parameters"]["truth_factors.bulk_modulus"]["ci95"] = [2, 1]
    with pytest.raises(InvalidInput, match=r"^variations.from_calibration.parameters.truth_factors.bulk_modulus: needs ci95"):
        parse_job({"variations": {"from_calibration": bad}})
    # Inline, as the service takes it.
    assert parse_job({"scenarios": [{"calibration": result}], "variations": {"from_calibration": result, "draws": 2}},
                     allow_files=False).variations is not None


@pytest.mark.slow
def test_a_tuning_job_tunes_on_the_calibrated_plant_and_its_uncertainty(calibrated: tuple[Path, dict[str, Any]]) -> None:
    path, result = calibrated
    spec = parse_job({"name": "on-calibrated", "scenarios": [{"calibration": str(path)}],
                      "variations": {"from_calibration": str(path), "draws": 2},
                      "aggregation": {"kind": "worst"}, "budget": {"max_simulations": 16, "max_wall_s": 60},
                      "strategy": {"local": "none", "batch_size": 8}})
    doc = run_tuning(spec)
    names = [s["name"] for s in doc["provenance"]["scenarios"]]
    assert len(names) == 3 and set(doc["metrics"]) == set(names)
    assert doc["provenance"]["scenarios"][0]["document"] == result["scenario"]
    assert doc["objective"]["value_rmse_deg"] is not None


def test_a_normalised_spec_with_from_calibration_parses_again(calibrated: tuple[Path, dict[str, Any]]) -> None:
    """The defaults written out (`model_dump`, as a stored or printed spec has them) are not
    ranges that clash with the calibration's; a range that says something still does."""
    _, result = calibrated
    spec = parse_job({"scenarios": [{"calibration": result}], "variations": {"from_calibration": result, "draws": 2}},
                     allow_files=False)
    dumped = spec.model_dump(mode="json")
    assert "truth_factors" in dumped["variations"]  # the defaults are there
    again = parse_job(dumped, allow_files=False)
    assert again.model_dump(mode="json") == dumped
    dumped["variations"]["truth_factors"] = {"low": 0.5, "high": 1.5}
    with pytest.raises(InvalidInput, match=r"^variations.truth_factors: not used with from_calibration"):
        parse_job(dumped, allow_files=False)
