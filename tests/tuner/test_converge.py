"""Accurate by default (issue 17, criterion 2): `tuner simulate` chooses the RK4 substeps per
scenario and gains, its rmse is within 0.5 % of the rmse at 8x those substeps, and it says which
substeps it used; the rule itself (`tuner.converge`)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import tuner
from models.scenario import preset
from tests.tuner.test_servo_sensor_dynamics import with_fields
from tuner.cli import main
from tuner.converge import MAX_SUBSTEPS, agree, converged
from tuner.gains import gain_vector, parse_gains
from tuner.simulate import prepare

# Gains tuned on rig-30m (docs/rig.md): with the switching term, and without it.
TUNED_SWITCHING = dict(k1=234.8, k2=242.4, k3=32.72, c1=12.77, c2=3.173, tau2=34.43, tau3=9.604e4, tau4=358.3,
                       b=327.6, eta=235.7, phi_b=0.05049)
TUNED_PLAIN = dict(k1=365.258, k2=147.946, k3=142.890, c1=4.43207, c2=15.5868, tau2=10.4843, tau3=135442.0,
                   tau4=0.00156544, b=308.287)
GAINS = {"paper-exp": tuner.PAPER_EXPERIMENT_GAINS, "paper-sim": tuner.PAPER_SIMULATION_GAINS,
         "tuned-switching": TUNED_SWITCHING, "tuned-plain": TUNED_PLAIN}


def rmse_at(scenario, gains, substeps: int) -> float:
    """rmse at `substeps`, on the virtual machine (no compile of a 16-64-substep structure)."""
    prep = prepare(scenario, "absmc", substeps, runs=1)
    g = gain_vector("absmc", parse_gains("absmc", gains))
    return float(prep.metrics(prep.model.summary_of(g, prep.inputs))["rmse_deg"])


@pytest.mark.slow
@pytest.mark.parametrize("gains", [pytest.param("paper-exp", marks=pytest.mark.acceptance), "paper-sim",
                                   "tuned-switching", "tuned-plain"])
def test_simulate_on_rig_30m_is_within_half_a_percent_of_8x(gains, capsys):
    assert main(["simulate", "--scenario", "rig-30m", "--json", "--gains",
                 ",".join(f"{k}={v}" for k, v in GAINS[gains].items())]) == 0
    out = json.loads(capsys.readouterr().out)
    n = out["substeps"]
    assert out["substeps_converged"] and n >= 8  # never the bare 2 it used to report unchecked
    fine = rmse_at("rig-30m", GAINS[gains], 8 * n)
    assert out["metrics"]["rmse_deg"] == pytest.approx(fine, rel=5e-3)


SECTION_14 = {
    "spool": {"valve": {"natural_frequency_hz": 150.0, "damping_ratio": 0.7}},
    "lag": {"sensors": {"pressure_lag_s": 0.001}},
    "latency": {"sensors": {"encoder_latency_samples": 2}},
    "all": {"valve": {"natural_frequency_hz": 150.0}, "sensors": {"pressure_lag_s": 0.0005, "encoder_latency_samples": 1}},
}


def rig_with(fields: str) -> dict:
    """rig-30m with the fields; all three together on paper-30m (on rig-30m, with the paper's
    gains, stick-slip makes that case wander by ~1 % over 4-64 substeps: see below)."""
    doc = preset("paper-30m" if fields == "all" else "rig-30m").document()
    for block, values in SECTION_14[fields].items():
        doc[block] = {**doc[block], **values}
    return doc


@pytest.mark.slow
@pytest.mark.acceptance
@pytest.mark.parametrize("fields", list(SECTION_14))
def test_simulate_with_section_14_is_within_half_a_percent_of_8x(fields):
    doc = rig_with(fields)
    r = tuner.simulate(doc, tuner.PAPER_EXPERIMENT_GAINS)
    assert r.converged
    assert r.metrics["rmse_deg"] == pytest.approx(rmse_at(doc, tuner.PAPER_EXPERIMENT_GAINS, 8 * r.substeps), rel=5e-3)


@pytest.mark.slow
@pytest.mark.acceptance
def test_a_run_that_never_settles_says_so():
    """rig-30m with a lightly damped 120 Hz spool under the paper's gains: stick-slip and the
    quantiser make rmse jump by ~1 % from one substep count to the next (measured 0.0693-0.0706
    deg over 2-64), so no count is within 0.5 % of a limit: the result must not claim one."""
    r = tuner.simulate(with_fields("rig-30m", "all"), tuner.PAPER_EXPERIMENT_GAINS)
    assert not r.converged and r.substeps == MAX_SUBSTEPS


def test_human_output_names_the_substeps(capsys):
    assert main(["simulate", "--scenario", "paper-ideal"]) == 0
    first = capsys.readouterr().out.splitlines()[0]
    assert "RK4 substeps 8" in first


def test_an_explicit_substeps_is_kept(capsys):
    assert main(["simulate", "--scenario", "paper-ideal", "--json", "--substeps", "3"]) == 0
    assert json.loads(capsys.readouterr().out)["substeps"] == 3
    assert main(["simulate", "--scenario", "paper-ideal", "--substeps", "0"]) == 2
    assert "--substeps" in capsys.readouterr().err


def test_simulate_many_reports_its_substeps_per_run():
    out = tuner.simulate_many("paper-ideal", [tuner.PAPER_EXPERIMENT_GAINS, tuner.PAPER_SIMULATION_GAINS])
    assert [m["substeps"] for m in out] == [8, 8]
    one = tuner.simulate("paper-ideal", tuner.PAPER_SIMULATION_GAINS)
    assert one.metrics["rmse_deg"] == out[1]["rmse_deg"]  # the same model, bit for bit


def test_the_rule_doubles_until_two_runs_agree():
    """A synthetic error ~ C/n^4: the doubling stops once n, 2n and 4n agree in a row."""
    calls: list[tuple[int, list[int]]] = []
    truth = [1.0, 2.0]
    scale = [0.5, 0.0]  # the first run converges slowly, the second at once

    def evaluate(n, idx):
        calls.append((n, list(idx)))
        return [{"rmse_deg": truth[i] * (1 + scale[i] * 2.0 / n**4), "max_deg": 95.0, "diverged": False} for i in idx]

    out = converged(evaluate, 2)
    assert [s for _, s, _ in out] == [32, 8] and all(ok for *_, ok in out)
    assert calls == [(2, [0, 1]), (4, [0, 1]), (8, [0, 1]), (16, [0]), (32, [0])]
    assert out[0][0]["rmse_deg"] == pytest.approx(1.0, rel=5e-3)


def test_the_rule_stops_at_its_limit_and_says_so():
    rng = np.random.default_rng(0)

    def evaluate(n, idx):
        return [{"rmse_deg": 1.0 + 0.05 * rng.standard_normal(), "max_deg": 95.0, "diverged": False} for _ in idx]

    (metrics, n, ok), = converged(evaluate, 1)
    assert n == MAX_SUBSTEPS and not ok


def test_agreement():
    m = {"rmse_deg": 0.02, "max_deg": 95.0, "diverged": False}
    assert agree(m, m | {"rmse_deg": 0.02004})
    assert not agree(m, m | {"rmse_deg": 0.0201})
    assert not agree(m, m | {"max_deg": 95.01})
    assert agree(m | {"diverged": True}, m | {"diverged": True}) and not agree(m, m | {"diverged": True})
