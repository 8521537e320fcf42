"""The closed-loop sample step of one controller over one scenario structure, as a CasADi SX
function built once: measure -> control law -> valve command -> RK4 over one sample.

    step(X[nx], col[ncol], g[ng], p[np]) -> (X_next[nx], y[ny])
    fast(X[nx], col[ncol], d[nd]) -> (X_next[nx], y[ny]),   d = pre(g, p)

`fast` is `step` with every subexpression that depends on the gains and parameters alone hoisted
into `pre` (evaluated once per rollout, not once per sample), and every division by such a value
turned into a multiplication by its precomputed reciprocal (the same values up to rounding).

`X = (plant state (xp, vp, PL, xv[, xv']), controller state..., x1m_prev, v_prev, delayed spool
inputs..., sensor state (lagged pressure, latency register; `models.sensors`)...)`; `col` holds the per-sample inputs
(`t, x1d` and its derivatives 1-3, pressure noise, then the time-only load at the 2*substeps+1
RK4 stage times of the interval); `g` the gains in `law.all_gains` order; `p` the numeric
parameters (plant, sensors, design model, loads).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from models.controllers import CONTROLLERS, ControllerLaw, Measurement, Reference, Theta
from models.metrics import ACCUMULATORS, summary_start, summary_update
from models.plant import (
    PLANT_FIELDS,
    PlantStructure,
    cover_position,
    delay_shift,
    initial_state,
    load_at,
    rk4_interval,
    unpack,
    valve_input,
)
from models.sensors import SensorStructure, initial_sensor_state, measure

COLUMN_ROWS = ("t", "x1d", "x1d_1", "x1d_2", "x1d_3", "noise_mpa")
NOISE_ROW = COLUMN_ROWS.index("noise_mpa")  # the row of `cols` whose sample 0 `init` reads
THETA_FIELDS = ("th1", "th2", "th3", "th4", "th5")
BASE_OUTPUTS = ("phi_deg", "u", "x1m", "x2m", "x3m", "xp", "vp", "PL_pa", "xv")


@dataclass(frozen=True)
class ModelKey:
    """Everything the symbolic graph depends on; numeric values are inputs."""

    controller: str
    plant: PlantStructure
    sensors: SensorStructure
    n_samples: int
    sample_time_s: float
    substeps: int

    @property
    def law(self) -> ControllerLaw:
        return CONTROLLERS[self.controller]

    @property
    def n_params(self) -> int:
        return self.plant.n_parameters + self.sensors.n_parameters + len(THETA_FIELDS)

    @property
    def outputs(self) -> tuple[str, ...]:
        return BASE_OUTPUTS + self.law.diagnostics


def _split(key: ModelKey, p: ca.SX) -> tuple[list[ca.SX], tuple[ca.SX, ...], Theta]:
    """Plant parameter list (plant fields + loads), sensor parameters, design model."""
    el = ca.vertsplit(p)
    n_pl = len(PLANT_FIELDS)
    n_s = key.sensors.n_parameters
    sens = tuple(el[n_pl : n_pl + n_s])
    th = Theta(*el[n_pl + n_s : n_pl + n_s + 5])
    plant_p = el[:n_pl] + el[n_pl + n_s + 5 :]
    return plant_p, sens, th


@dataclass(frozen=True)
class Step:
    """The sample step (`step`, in g and p), its hoisted form (`fast`, `pre`) and `init`."""

    step: ca.Function
    fast: ca.Function
    pre: ca.Function
    init: ca.Function


def build_step(key: ModelKey) -> Step:
    """The sample step above, its hoisted form and `init(g, p, noise0) -> X0`."""
    law = key.law
    ng, nc, nd = len(law.all_gains), len(law.state_names), key.plant.delay_samples
    npx, ns = key.plant.n_states, key.sensors.n_states
    nx = npx + nc + 2 + nd + ns
    X = ca.SX.sym("X", nx)
    col = ca.SX.sym("col", len(COLUMN_ROWS) + 2 * key.substeps + 1)
    g_vec = ca.SX.sym("g", ng)
    p = ca.SX.sym("p", key.n_params)
    gains = dict(zip(law.all_gains, ca.vertsplit(g_vec), strict=True))
    plant_p, sens, th = _split(key, p)
    P, _ = unpack(plant_p)
    ts = key.sample_time_s

    t, x1d, d1, d2, d3, noise, *f_stage = ca.vertsplit(col)
    xs = ca.vertsplit(X)
    plant_x, cstate, x1m_prev, v_prev = xs[:npx], xs[npx : npx + nc], xs[npx + nc], xs[npx + nc + 1]
    register = xs[npx + nc + 2 : npx + nc + 2 + nd]  # the delayed spool inputs, oldest first
    sensor_x = xs[npx + nc + 2 + nd :]
    # The encoder and the metrics read the cover (the piston's position unless the linkage has
    # play); f_stage[0] is the time-only load at t.
    xc = cover_position(key.plant, plant_p, plant_x[0], plant_x[1], f_stage[0])
    x1m, x2m, x3m, sensor_next = measure(
        key.sensors, sens, P["r"], ts, xc, plant_x[1], plant_x[2], noise, x1m_prev, v_prev, sensor_x
    )
    u, c_next, diag = law.step(gains, th, Measurement(x1m, x2m, x3m), Reference(x1d, d1, d2, d3), cstate, ts)
    i_cmd = valve_input(key.plant, plant_p, u)  # clipped to [-1, 1], then the dead band
    i_drive, register_next = delay_shift(register, i_cmd)
    x_next = rk4_interval(key.plant, plant_p, plant_x, i_drive, ts, key.substeps, f_stage, t)
    X_next = ca.vertcat(*x_next, *c_next, x1m, x2m, *register_next, *sensor_next)
    phi_deg = xc / P["r"] * (180 / ca.pi)
    y = ca.vertcat(phi_deg, u, x1m, x2m, x3m, *plant_x[:4], *(diag[n] for n in law.diagnostics))
    both = ca.cse(ca.vertcat(X_next, y))  # merge repeated parameter-only subexpressions
    X_next, y = both[:nx], both[nx:]
    step = ca.Function("step", [X, col, g_vec, p], [X_next, y], ["X", "col", "g", "p"], ["X_next", "y"])

    noise0 = ca.SX.sym("noise0")
    x0 = initial_state(key.plant, plant_p)
    xc0 = cover_position(key.plant, plant_p, x0[0], x0[1], load_at(key.plant, plant_p, 0, 0, 0, part="time"))
    s0 = initial_sensor_state(key.sensors, sens, P["r"], xc0, x0[2])
    x1m0, _, x3m0, _ = measure(key.sensors, sens, P["r"], ts, xc0, x0[1], x0[2], noise0, 0, 0, s0)
    # The measured velocity at k = 0 is 0 (v_raw_0 = 0, v_-1 = 0), or the true one (0) unfiltered.
    c0 = law.init(gains, th, Measurement(x1m0, 0, x3m0))
    # The delay's first commands are 0; the sensor state is the one before sample 0 (the step
    # of sample 0 reads it again and gives the same x1m0, x3m0).
    X0 = ca.vertcat(*x0, *c0, x1m0, 0, *([0] * nd), *s0)
    init = ca.Function("init", [g_vec, p, noise0], [X0], ["g", "p", "noise0"], ["X0"])
    fast, pre = hoist_parameters(step, n_varying=2)
    return Step(step, fast, pre, init)


def hoist_parameters(f: ca.Function, n_varying: int) -> tuple[ca.Function, ca.Function]:
    """Split an SX function whose first `n_varying` inputs vary per call and whose other inputs
    (`data`) are fixed over a loop into `fast(varying..., d) -> outputs` and `pre(data...) -> d`.

    `d` holds every subexpression of the data alone that a varying expression uses, and the
    reciprocal of every data-only divisor (`x / y` becomes `x * (1/y)`: one rounding apart).
    The expression graph is rebuilt instruction by instruction, so the math is unchanged otherwise.
    """
    ins = f.sx_in()
    value: dict[int, Any] = {}  # work slot -> its SX expression
    is_data: dict[int, bool] = {}  # work slot -> depends on data inputs / constants only
    hoisted: dict[tuple[str, int], int] = {}  # (kind, element hash) of a data expression -> index in d
    d_exprs: list[Any] = []
    d_syms: list[Any] = []

    def symbol(expr: Any, reciprocal: bool = False) -> Any:
        """The d entry for a data-only expression or its reciprocal (constants stay inline)."""
        if expr.is_constant():
            return ca.SX(1.0 / float(expr)) if reciprocal else expr
        key = ("1/" if reciprocal else "", expr.element_hash())
        if key not in hoisted:
            hoisted[key] = len(d_exprs)
            d_exprs.append(1 / expr if reciprocal else expr)
            d_syms.append(ca.SX.sym(f"d{len(d_syms)}"))
        return d_syms[hoisted[key]]

    outs: list[list[Any]] = [[ca.SX(0)] * f.nnz_out(j) for j in range(f.n_out())]
    for k in range(f.n_instructions()):
        op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            value[o[0]], is_data[o[0]] = ins[i[0]].nz[i[1]], i[0] >= n_varying
        elif op == ca.OP_CONST:
            value[o[0]], is_data[o[0]] = ca.SX(f.instruction_constant(k)), True
        elif op == ca.OP_OUTPUT:
            outs[o[0]][o[1]] = symbol(value[i[0]]) if is_data[i[0]] else value[i[0]]
        elif all(is_data[j] for j in i):  # data-only: build as is, hoisted where first used
            args = [value[j] for j in i]
            value[o[0]] = ca.SX.unary(op, args[0]) if len(i) == 1 else ca.SX.binary(op, *args)
            is_data[o[0]] = True
        else:
            args = [symbol(value[j]) if is_data[j] else value[j] for j in i]
            if op == ca.OP_DIV and is_data[i[1]]:
                value[o[0]] = args[0] * symbol(value[i[1]], reciprocal=True)
            elif len(i) == 1:
                value[o[0]] = ca.SX.unary(op, args[0])
            else:
                value[o[0]] = ca.SX.binary(op, *args)
            is_data[o[0]] = False
    d = ca.vertcat(*d_syms)
    out_exprs = [ca.reshape(ca.vertcat(*nz), f.size_out(j)) for j, nz in enumerate(outs)]
    out_exprs = ca.vertsplit(ca.cse(ca.vertcat(*out_exprs)), [0, *np.cumsum([f.nnz_out(j) for j in range(f.n_out())])])
    varying = [ins[j] for j in range(n_varying)]
    fast = ca.Function(
        f"{f.name()}_fast", [*varying, d], out_exprs, [*f.name_in()[:n_varying], "d"], f.name_out()
    )
    pre = ca.Function(f"{f.name()}_pre", ins[n_varying:], [ca.vertcat(*d_exprs)], f.name_in()[n_varying:], ["d"])
    return fast, pre


@functools.lru_cache(maxsize=64)
def build_time_load(key: ModelKey) -> ca.Function:
    """`time_load(t, p) -> F`: the time-only load terms [N] at time t (evaluate it over many
    times with `evaluate_elementwise`)."""
    t = ca.SX.sym("t")
    p = ca.SX.sym("p", key.n_params)
    plant_p, _, _ = _split(key, p)
    return ca.Function("time_load", [t, p], [load_at(key.plant, plant_p, t, 0, 0, part="time")])


def _libm(fn: Callable[[float], float], edge: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """`fn` from C's libm elementwise (the function CasADi's virtual machine calls, so results are
    bit for bit its own; NumPy's vectorised transcendentals differ in the last bit). Where Python's
    `math` raises instead of returning C's value (sin(inf), log(0), exp(1000): ValueError or
    OverflowError), `edge`, NumPy's ufunc, gives C's nan or inf."""

    def one(x: float) -> float:
        try:
            return fn(x)
        except (ValueError, OverflowError):
            with np.errstate(all="ignore"):
                return float(edge(x))

    def apply(x: Any) -> Any:
        if isinstance(x, np.ndarray):
            return np.fromiter(map(one, x.ravel().tolist()), float, x.size).reshape(x.shape)
        return one(float(x))

    return apply


def _as_float(x: Any) -> Any:
    return x.astype(float) if isinstance(x, np.ndarray) else float(x)


_UNARY: dict[int, Callable[[Any], Any]] = {
    ca.OP_ASSIGN: lambda x: x, ca.OP_NEG: np.negative, ca.OP_SQRT: np.sqrt, ca.OP_SQ: lambda x: x * x,
    ca.OP_TWICE: lambda x: x + x, ca.OP_FLOOR: np.floor, ca.OP_CEIL: np.ceil, ca.OP_FABS: np.abs,
    ca.OP_SIGN: np.sign, ca.OP_INV: lambda x: 1.0 / x, ca.OP_NOT: lambda x: _as_float(x == 0),
    ca.OP_EXP: _libm(math.exp, np.exp), ca.OP_LOG: _libm(math.log, np.log),
    ca.OP_SIN: _libm(math.sin, np.sin), ca.OP_COS: _libm(math.cos, np.cos),
    ca.OP_TAN: _libm(math.tan, np.tan), ca.OP_TANH: _libm(math.tanh, np.tanh),
    ca.OP_LOG1P: _libm(math.log1p, np.log1p), ca.OP_EXPM1: _libm(math.expm1, np.expm1),
}
_BINARY: dict[int, Callable[[Any, Any], Any]] = {
    ca.OP_ADD: np.add, ca.OP_SUB: np.subtract, ca.OP_MUL: np.multiply, ca.OP_DIV: np.divide,
    ca.OP_FMIN: np.fmin, ca.OP_FMAX: np.fmax,
    ca.OP_LT: lambda a, b: _as_float(a < b), ca.OP_LE: lambda a, b: _as_float(a <= b),
    ca.OP_EQ: lambda a, b: _as_float(a == b), ca.OP_NE: lambda a, b: _as_float(a != b),
    ca.OP_IF_ELSE_ZERO: lambda c, x: np.where(c != 0, x, 0.0),
}


def evaluate_elementwise(f: ca.Function, args: Sequence[Sequence[Any]]) -> list[Any] | None:
    """Evaluate the SX function `f` once for many points at a time: `args[j][k]` is the k-th
    nonzero of input j, a float or an array (every array of one shape: one value per point).
    Returns the output nonzeros (floats or arrays), or None when `f` uses an operation this
    interpreter lacks (call CasADi then). The same instructions and the same libm as CasADi's
    virtual machine, so the same values bit for bit, without building a `Function.map`."""
    with np.errstate(all="ignore"):  # C's arithmetic: inf and nan, no warnings
        return _run(f, args)


def _run(f: ca.Function, args: Sequence[Sequence[Any]]) -> list[Any] | None:
    work: dict[int, Any] = {}
    out: list[Any] = [0.0] * f.nnz_out(0)
    for k in range(f.n_instructions()):
        op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            work[o[0]] = args[i[0]][i[1]]
        elif op == ca.OP_CONST:
            work[o[0]] = f.instruction_constant(k)
        elif op == ca.OP_OUTPUT:
            if o[0] != 0:
                return None
            out[o[1]] = work[i[0]]
        elif op in _UNARY:
            work[o[0]] = _UNARY[op](work[i[0]])
        elif op in _BINARY:
            work[o[0]] = _BINARY[op](work[i[0]], work[i[1]])
        else:
            return None
    return out


# -- the summary accumulators appended to a step (the scalar rollout and the SIMD lanes) --------

def loop_start(X0: Any, d: Any, p: Any, lim: Any) -> tuple[Any, Any]:
    """The accumulating loop's start `Xa0 = [X0; summary_start()]` and its per-rollout constants
    `da = [d; 180/(pi r), Qr, low, high]` (see `accumulating`), in SX or MX; `X0 = init(g, p,
    cols[NOISE_ROW, 0])`, `d = pre(g, p)`."""
    r, qr = p[PLANT_FIELDS.index("r")], p[PLANT_FIELDS.index("Qr")]
    return ca.vertcat(X0, *summary_start()), ca.vertcat(d, 180 / np.pi / r, qr, lim[0], lim[1])


def accumulating(fast: ca.Function, rows: tuple[str, ...]) -> ca.Function:
    """`fast` with the summary accumulators appended to its state:
    `([X; acc], col, [d; 180/(pi r), Qr, low, high]) -> ([X_next; acc_next], y)`."""
    nx, nd, na = fast.size1_in(0), fast.size1_in(2), len(ACCUMULATORS)
    Xa, col, da = ca.SX.sym("Xa", nx + na), ca.SX.sym("col", fast.size1_in(1)), ca.SX.sym("da", nd + 4)
    X_next, y = fast(Xa[:nx], col, da[:nd])
    to_deg, qr, low, high = ca.vertsplit(da[nd:])
    acc = summary_update(
        ca.vertsplit(Xa[nx:]), col[0], y[rows.index("phi_deg")], col[1] * to_deg, y[rows.index("u")], y[rows.index("xp")],
        qr, low, high,
    )
    return ca.Function("acc_step", [Xa, col, da], [ca.vertcat(X_next, *acc), y], ["Xa", "col", "da"], ["Xa_next", "y"])
