"""`tuner.steps.evaluate_elementwise`, the NumPy interpreter of SX instructions used without a
compiler: the same values as CasADi's virtual machine, edge inputs included (C's libm returns
nan or inf where Python's `math` raises)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from tuner.steps import evaluate_elementwise

EDGES = [math.inf, -math.inf, 0.0, -1.0, 1000.0, -1000.0, 1e306, 0.5, math.nan]


def test_transcendentals_at_edge_inputs_match_casadi() -> None:
    x = ca.SX.sym("x")
    outs = [ca.sin(x), ca.cos(x), ca.tan(x), ca.exp(x), ca.log(x), ca.tanh(x),
            ca.log1p(x), ca.expm1(x), ca.sin(2 * math.pi * 3.5e306 * x)]  # fmt: skip
    f = ca.Function("f", [x], [ca.vertcat(*outs)])  # one output: what the interpreter takes
    got = evaluate_elementwise(f, [[np.array(EDGES)]])
    assert got is not None
    for k, out in enumerate(got):
        want = [float(f(v)[k]) for v in EDGES]  # CasADi's virtual machine
        np.testing.assert_array_equal(np.asarray(out, dtype=float), want, err_msg=str(outs[k]))
    scalar = evaluate_elementwise(f, [[math.inf]])  # one point, as a float
    assert scalar is not None and math.isnan(float(scalar[0]))
