"""Acceptance: exact gradients agree with central finite differences."""

import pytest

import tuner
from models.scenario import preset
from tuner.rollout import DEFAULT_SUBSTEPS

GAINS = dict(tuner.PAPER_EXPERIMENT_GAINS, tau2=10.0, tau3=1e4, tau4=0.1)
TUNED = ("k1", "k2", "k3", "c1", "c2", "tau2", "tau3", "tau4", "b")


def _scenarios():
    s30 = preset("paper-30m")
    fine = s30.model_copy(update={"sensors": s30.sensors.model_copy(update={"encoder_resolution_deg": 0.0})})
    return {"paper-ideal": preset("paper-ideal"), "paper-30m-no-quantisation": fine}


@pytest.mark.parametrize("name", ["paper-ideal", "paper-30m-no-quantisation"])
def test_gradient_matches_central_differences(name):
    sc = _scenarios()[name]
    exact = tuner.gradient(sc, GAINS)
    for signal, row in exact.jacobian.items():
        scale = max(abs(row[g]) for g in TUNED)
        for g in TUNED:
            h = 1e-4 * abs(GAINS[g])
            # "~0": next to the other gains, or a change of the signal (e.g. the final angle,
            # ~95 deg) too small for double-precision differences to resolve to 1e-4.
            if abs(row[g]) < 1e-3 * scale or abs(row[g] * h) < 1e-8 * abs(exact.signals[signal]):
                continue
            up = tuner.gradient(sc, dict(GAINS, **{g: GAINS[g] + h})).signals[signal]
            down = tuner.gradient(sc, dict(GAINS, **{g: GAINS[g] - h})).signals[signal]
            fd = (up - down) / (2 * h)
            assert abs(fd - row[g]) <= 1e-4 * abs(row[g]), (signal, g, row[g], fd)


def test_gradient_signals_match_the_simulation():
    r = tuner.simulate("paper-30m", GAINS, substeps=DEFAULT_SUBSTEPS)  # the gradient's own substeps
    gr = tuner.gradient("paper-30m", GAINS)
    assert gr.signals["rmse_deg"] == pytest.approx(r.metrics["rmse_deg"], rel=1e-12)
    assert gr.signals["max_deg"] == pytest.approx(r.metrics["max_deg"], rel=1e-12)
    assert gr.signals["final_deg"] == pytest.approx(r.metrics["final_err_deg"] + 95, rel=1e-12)


@pytest.mark.parametrize("controller", ["smc_dob", "smc", "pi"])
def test_baseline_controllers_gradients_match_central_differences(controller):
    from tuner.gains import DEFAULT_GAINS

    sc = preset("paper-ideal")
    gains = DEFAULT_GAINS[controller]
    exact = tuner.gradient(sc, gains, controller)
    row = exact.jacobian["rmse_deg"]
    scale = max(abs(v) for v in row.values())
    checked = 0
    for g, v in row.items():
        if g not in gains or abs(v) < 1e-3 * scale:
            continue
        h = 1e-4 * abs(gains[g])
        up = tuner.gradient(sc, dict(gains, **{g: gains[g] + h}), controller).signals["rmse_deg"]
        down = tuner.gradient(sc, dict(gains, **{g: gains[g] - h}), controller).signals["rmse_deg"]
        assert abs((up - down) / (2 * h) - v) <= 1e-4 * abs(v), (g, v)
        checked += 1
    assert checked >= 2
