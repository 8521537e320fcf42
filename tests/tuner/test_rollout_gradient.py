"""The 1-seed gradient of rmse_deg and the hoisted sample step agree with their references."""

import casadi as ca
import numpy as np
import pytest

import tuner
from models.scenario import preset
from tuner.gains import gain_vector, parse_gains
from tuner.rollout import Inputs, model_key
from tuner.simulate import prepare
from tuner.steps import build_step

GAINS = dict(tuner.PAPER_EXPERIMENT_GAINS, tau2=10.0, tau3=1e4, tau4=0.1)


@pytest.mark.parametrize("name", ["paper-30m", "paper-ideal"])
def test_gradient_is_the_rmse_row_of_the_jacobian(name):
    prep = prepare(name, "absmc")
    g = gain_vector("absmc", parse_gains("absmc", GAINS))
    args = (g, prep.inputs.p, prep.inputs.cols, prep.inputs.lim)
    rmse, grad = prep.model.gradient(*args)
    signals, J = prep.model.jacobian(*args)
    assert float(rmse) == float(signals[0])
    np.testing.assert_allclose(np.array(grad).ravel(), np.array(J)[0], rtol=1e-9, atol=1e-15)


def test_hoisted_step_matches_the_step():
    sc = preset("paper-30m")
    key = model_key(sc, "absmc")
    st = build_step(key)
    inputs = Inputs.of(sc, key)
    g = gain_vector("absmc", parse_gains("absmc", GAINS))
    d = st.pre(g, inputs.p)
    x = st.init(g, inputs.p, inputs.cols[5, 0])
    for k in range(0, 3000, 7):  # along a real trajectory; reciprocals: rounding apart
        col = inputs.cols[:, k]
        x_next, y = st.step(x, col, g, inputs.p)
        x_next_fast, y_fast = st.fast(x, col, d)
        np.testing.assert_allclose(np.array(x_next_fast), np.array(x_next), rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(np.array(y_fast), np.array(y), rtol=1e-10, atol=1e-13)
        for _ in range(7):
            x, _ = st.step(x, inputs.cols[:, k], g, inputs.p)
    assert not any(st.fast.instruction_id(i) == ca.OP_DIV for i in range(st.fast.n_instructions()))
