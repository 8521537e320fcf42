"""The notebook API and the batch path."""

import numpy as np
import pytest

import tuner
from models.errors import InvalidInput
from models.scenario import preset, scenario_from_document


def test_batch_equals_single_runs():
    sets = [tuner.PAPER_EXPERIMENT_GAINS, tuner.PAPER_SIMULATION_GAINS, dict(tuner.PAPER_EXPERIMENT_GAINS, k3=90.0)]
    batch = tuner.simulate_many("paper-30m", sets)
    for g, m in zip(sets, batch, strict=True):
        single = tuner.simulate("paper-30m", g)
        assert m["substeps"] == single.substeps  # each run at the substeps where it converged
        assert m == pytest.approx(single.metrics, rel=1e-12)
    fixed = tuner.simulate_many("paper-30m", sets, substeps=2)
    assert fixed[1] == pytest.approx(tuner.simulate("paper-30m", sets[1], substeps=2).metrics, rel=1e-12)


def test_every_controller_runs_and_tracks():
    from tuner.gains import DEFAULT_GAINS

    for controller, gains in DEFAULT_GAINS.items():
        r = tuner.simulate("paper-30m", gains, controller)
        assert not r.metrics["diverged"], controller
        assert r.metrics["rmse_deg"] < 5.0, controller
        assert r.phi_deg.shape == r.u.shape == (8001,)


def test_diverging_run_reports_diverged_without_raising():
    doc = preset("paper-30m").document()
    doc["load"].append({"kind": "step", "force_n": -5e7, "time_s": 1.0})
    sc = scenario_from_document(doc)
    r = tuner.simulate(sc, tuner.PAPER_EXPERIMENT_GAINS)
    assert r.metrics["diverged"] is True
    assert all(v is None for k, v in r.metrics.items() if k not in ("diverged", "substeps"))


def test_bad_gains_name_the_field():
    with pytest.raises(InvalidInput, match=r"gains\.k2: missing"):
        tuner.simulate("paper-30m", {"k1": 1.0})
    with pytest.raises(InvalidInput, match=r"gains\.b: must be finite"):
        tuner.simulate("paper-30m", dict(tuner.PAPER_EXPERIMENT_GAINS, b=float("nan")))
    with pytest.raises(InvalidInput, match=r"gains\.zz"):
        tuner.simulate("paper-30m", dict(tuner.PAPER_EXPERIMENT_GAINS, zz=1.0))


def test_gain_set_document_is_accepted():
    doc = {"schema": "gainset/v1", "controller": "absmc", "gains": tuner.PAPER_EXPERIMENT_GAINS}
    assert np.isclose(tuner.simulate("paper-30m", doc).metrics["rmse_deg"], 0.02477, rtol=1e-3)


def test_virtual_machine_fallback_without_a_compiler():
    import json
    import os
    import subprocess
    import sys

    env = os.environ | {"TUNER_NO_COMPILE": "1"}
    r = subprocess.run([sys.executable, "-m", "tuner.cli", "simulate", "--scenario", "paper-ideal", "--json"],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    vm = json.loads(r.stdout)["metrics"]
    native = tuner.simulate("paper-ideal", tuner.PAPER_EXPERIMENT_GAINS).metrics
    assert vm == pytest.approx(native, rel=1e-9)


def test_metrics_folded_in_the_loop_match_the_trajectories():
    r = tuner.simulate("paper-30m", tuner.PAPER_EXPERIMENT_GAINS, substeps=2)  # the gradient's substeps
    err = r.phi_deg - r.signals["phi_d_deg"]
    m = r.metrics
    assert m["rmse_deg"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-9)
    assert m["max_deg"] == pytest.approx(r.phi_deg.max(), abs=1e-12)
    assert m["max_abs_err_deg"] == pytest.approx(np.abs(err).max(), abs=1e-12)
    assert m["u_tv"] == pytest.approx(np.abs(np.diff(r.u)).sum(), rel=1e-9)
    summary_only = tuner.simulate_many("paper-30m", [tuner.PAPER_EXPERIMENT_GAINS], substeps=2)[0]
    assert summary_only == pytest.approx(m, rel=1e-12)
    g = tuner.gradient("paper-30m", tuner.PAPER_EXPERIMENT_GAINS)
    assert g.signals["rmse_deg"] == pytest.approx(m["rmse_deg"], rel=1e-12)
    assert g.signals["max_deg"] == pytest.approx(m["max_deg"], rel=1e-12)


def test_trajectories_are_the_casadi_calls_bit_for_bit():
    from tuner.gains import gain_vector, parse_gains
    from tuner.simulate import prepare

    prep = prepare("paper-30m")
    g = gain_vector("absmc", parse_gains("absmc", tuner.PAPER_EXPERIMENT_GAINS))
    summary, Y = prep.model.rollout(g, prep.inputs.p, prep.inputs.cols, prep.inputs.lim)
    r = tuner.simulate("paper-30m", tuner.PAPER_EXPERIMENT_GAINS, substeps=2)  # prepare's default
    for row, name in zip(np.array(Y), prep.model.key.outputs, strict=True):
        assert np.array_equal(r.signals[name], row), name
    assert r.metrics == prep.metrics(np.array(summary))


@pytest.mark.parametrize("substeps", [2, 8])
def test_load_columns_are_casadis_map_bit_for_bit(substeps):
    """The time-only loads come from the same CasADi expression, evaluated on NumPy arrays."""
    from models.plant import stage_times
    from tuner.rollout import input_columns, model_key, parameter_vector
    from tuner.steps import build_time_load

    doc = preset("paper-50m").document()
    doc["load"] += [{"kind": "step", "force_n": 500, "time_s": 4.0}, {"kind": "constant", "force_n": 300}]
    doc["load"][3]["phase_rad"] = 0.3
    sc = scenario_from_document(doc)
    key = model_key(sc, "absmc", substeps)
    p = parameter_vector(sc)
    cols = input_columns(sc, key, p)
    stages = np.vstack(stage_times(cols[0], sc.sample_time_s, substeps))
    mapped = np.array(build_time_load(key).map(stages.size)(stages.reshape(1, -1, order="F"), p))
    assert np.array_equal(cols[6:], mapped.reshape(stages.shape, order="F"))
