"""Acceptance (issue 17, criterion 3): calibration with the spec section-14 paths on runs made
inside the model family finds the spool's frequency and damping, the pressure lag and the encoder
latency, and its holdout replays at the encoder floor. (Its wall time is in `bench.calibration`.)"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from models.scenario import load_scenario, preset
from tests.reference_model import simulate_reference
from tuner.calibrate import replay_recording, run_calibration
from tuner.gains import PAPER_EXPERIMENT_GAINS, PAPER_SIMULATION_GAINS
from tuner.recordings import format_recording, parse_recording


def truth() -> dict[str, Any]:
    doc = preset("rig-30m").document()
    doc["name"] = "truth-14"
    doc["truth_factors"]["bulk_modulus"] = 0.7
    doc["friction"]["coulomb_n"] = 350.0
    doc["valve"].update({"natural_frequency_hz": 80.0, "damping_ratio": 0.6})
    doc["sensors"].update({"pressure_lag_s": 0.0008, "encoder_latency_samples": 1})
    doc["control_delay_samples"] = 2
    return doc


HOLDOUT_GAINS = {"k1": 320.0, "k2": 200.0, "k3": 120.0, "c1": 60.0, "c2": 90.0, "tau2": 0.0, "tau3": 0.0,
                 "tau4": 0.0, "b": 650.0}
RUNS = {"a.csv": ((95, 6), PAPER_EXPERIMENT_GAINS, 1), "b.csv": ((70, 4), PAPER_EXPERIMENT_GAINS, 2),
        "c.csv": ((85, 5), PAPER_SIMULATION_GAINS, 3), "h.csv": ((60, 3), HOLDOUT_GAINS, 4)}


LOG_SUBSTEPS = 16  # the runs are logged by the tests' independent reference at 16 RK4 substeps


def logged(name: str) -> str:
    """A run of the truth logged as a rig logs it (what the controller read and commanded), made
    by the independent reference simulator, not by the product's rollout."""
    (target, move), gains, seed = RUNS[name]
    doc = json.loads(json.dumps(truth()))
    doc["reference"] = {"kind": "quintic", "start_deg": 0, "target_deg": target, "move_time_s": move}
    doc["sensors"]["noise_seed"] = seed
    res = simulate_reference(doc, gains, substeps=LOG_SUBSTEPS)
    return format_recording(res["t"], res["u"], res["angle_meas_deg"], res["pressure_meas_mpa"])


@pytest.fixture(scope="module")
def texts() -> dict[str, str]:
    return {n: logged(n) for n in RUNS}


SPEC: dict[str, Any] = {
    "base": "rig-30m", "runs": ["a.csv", "b.csv", "c.csv"], "holdout": ["h.csv"],
    "parameters": {
        "truth_factors.bulk_modulus": {"low": 0.4, "high": 2.0},
        "friction.coulomb_n": {"low": 0, "high": 600},
        "valve.natural_frequency_hz": {"low": 20, "high": 400, "log": True},
        "valve.damping_ratio": {"low": 0.2, "high": 1.5},
        "sensors.pressure_lag_s": {"low": 0, "high": 0.005},
        "sensors.encoder_latency_samples": {"low": 0, "high": 2},
        "control_delay_samples": {"low": 1, "high": 3},
    },
    "starts": 2,
}


def test_replay_applies_the_sensor_models(texts: dict[str, str]) -> None:
    """The true scenario replays its own log at the encoder's quantisation floor (q/sqrt(12)),
    and only with the latency and the lag applied."""
    sc = load_scenario(truth())
    run = parse_recording(texts["a.csv"], "a.csv", sc.sample_time_s)
    m = replay_recording(sc, run).metrics
    assert m["angle_rmse_deg"] < 0.0027 / np.sqrt(12) * 1.05
    assert m["load_pressure_rmse_mpa"] < 0.0105  # the noise, 0.01 MPa
    doc = truth()
    doc["sensors"]["encoder_latency_samples"] = 0
    assert replay_recording(load_scenario(doc), run).metrics["angle_rmse_deg"] > 2 * m["angle_rmse_deg"]
    doc = truth()
    doc["sensors"]["pressure_lag_s"] = 0.0
    assert replay_recording(load_scenario(doc), run).metrics["load_pressure_rmse_mpa"] > 1.5 * m["load_pressure_rmse_mpa"]


def test_calibration_finds_the_servo_and_sensor_dynamics(texts: dict[str, str]) -> None:
    out = run_calibration(SPEC, texts)
    p = out["parameters"]
    assert p["valve.natural_frequency_hz"]["estimate"] == pytest.approx(80.0, rel=0.05)
    assert p["valve.damping_ratio"]["estimate"] == pytest.approx(0.6, rel=0.10)
    assert p["sensors.pressure_lag_s"]["estimate"] == pytest.approx(0.0008, rel=0.10)
    assert p["sensors.encoder_latency_samples"]["estimate"] == 1
    assert p["control_delay_samples"]["estimate"] == 2
    assert set(p["sensors.encoder_latency_samples"]["searched"]) == {"0", "1", "2"}
    # Every (delay, latency) pair's screening cost, comparable with each other: the true pair
    # screens lowest, one more sample of either far above it (a campaign's corners read this).
    screened = p["control_delay_samples"]["screened"]
    assert len(screened) == len(p["control_delay_samples"]["searched"]) * 3
    assert min(screened, key=screened.get) == "2,1"
    assert screened["3,1"] > 10 * screened["2,1"] and screened["2,2"] > 10 * screened["2,1"]
    # The screening's finalists carried on over longer prefixes: the chosen pair on every stage
    # (the last one the whole runs), each finalist on the stages until it was dropped.
    cont = p["control_delay_samples"]["continued"]
    stages = cont["stage_samples"]
    assert stages == sorted(stages) and len(cont["costs"]["2,1"]) == len(stages)
    whole = {pair: c[-1] for pair, c in cont["costs"].items() if len(c) == len(stages)}
    assert min(whole, key=whole.get) == "2,1"  # the fitted pair is the best on the whole runs
    assert all(1 <= len(c) <= len(stages) for c in cont["costs"].values()) and set(cont["costs"]) <= set(screened)
    assert out["holdout"]["h.csv"]["angle_rmse_deg"] <= 0.002
    # The fitted scenario has the second-order spool the base did not have.
    fitted = load_scenario(out["scenario"])
    assert fitted.valve.second_order and not preset("rig-30m").valve.second_order
    assert fitted.sensors.encoder_latency_samples == 1


def test_a_fit_at_few_substeps_is_polished_at_the_substeps_the_replays_need(texts: dict[str, str]) -> None:
    """`fit_substeps`: fitted at 2 RK4 substeps, then polished (at most `polish_evaluations`) at
    the substeps the replays need at the solution, which the result reports: the same answer as
    the fit at those substeps throughout, from a start that is near it (as a campaign's final fit
    starts from a fold's fit)."""
    near = truth()
    near["truth_factors"]["bulk_modulus"] *= 1.1
    near["valve"]["natural_frequency_hz"] = 70.0
    spec = {**SPEC, "base": near, "starts": 1, "continuation": False, "max_evaluations": 30,
            "parameters": {k: v for k, v in SPEC["parameters"].items() if k not in
                           ("sensors.encoder_latency_samples", "control_delay_samples")}}
    full = run_calibration(spec, texts)
    fast = run_calibration({**spec, "fit_substeps": 2, "polish_evaluations": 8}, texts)
    assert fast["search"]["substeps"] == full["search"]["substeps"] > 2
    for path in ("valve.natural_frequency_hz", "valve.damping_ratio", "sensors.pressure_lag_s"):
        assert fast["parameters"][path]["estimate"] == pytest.approx(full["parameters"][path]["estimate"], rel=0.02)
    assert fast["holdout"]["h.csv"]["angle_rmse_deg"] <= 0.002
