"""The whole closed loop over a scenario, built once per model structure, compiled, and reused
for simulation, gradients and batches.

    rollout(g[ng], p[np], cols[6 x (N+1)], lim[2]) -> (summary[9], Y[ny x (N+1)])
    jacobian(g, p, cols, lim)                       -> (signals[3], J[3 x ng])
    signals = (rmse_deg, max_deg, final_deg) on the true angle at the N+1 samples

`Y` rows are `ModelKey.outputs` (angle, control, measurements, plant state, diagnostics).
The loop is `step.mapaccum(N+1)` over the symbolic sample step of `tuner.steps`.
"""

from __future__ import annotations

import functools
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from models.design import DesignModel
from models.metrics import reference_entry_s, summary_expr
from models.plant import PLANT_FIELDS, PlantStructure, plant_parameters, stage_times
from models.reference import quintic_deg
from models.scenario import Scenario
from models.sensors import SensorStructure, pressure_noise_mpa, sensor_parameters
from tuner.compile import NativeFunction, compile_library
from tuner.steps import ModelKey, build_step, build_time_load

SIGNALS = ("rmse_deg", "max_deg", "final_deg")
DEFAULT_SUBSTEPS = 2
BATCH_THREADS = 2
BLOCK = 8  # samples unrolled into one compiled SX block
MAPACCUM_BASE = 25  # nesting base of the chains of blocks (fewer levels: fewer copies)


def model_key(sc: Scenario, controller: str, substeps: int = DEFAULT_SUBSTEPS) -> ModelKey:
    return ModelKey(controller, PlantStructure.of(sc), SensorStructure.of(sc), sc.n_samples, sc.sample_time_s, substeps)


def parameter_vector(sc: Scenario) -> NDArray[np.float64]:
    """`p` in the layout of `tuner.steps`: plant (true values, loads spliced in), sensors, thetas."""
    plant = plant_parameters(sc)
    n = len(PLANT_FIELDS)
    th = DesignModel.from_nominal(sc.nominal).as_tuple()
    return np.array(plant[:n] + sensor_parameters(sc) + list(th) + plant[n:], dtype=float)


def input_columns(sc: Scenario, key: ModelKey, p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-sample inputs, shape (6 + 2*substeps + 1, N+1): time, reference x1d and derivatives
    [m...], pressure noise [MPa], and the time-only load [N] at the interval's RK4 stage times."""
    t: NDArray[np.float64] = np.arange(sc.n_samples + 1, dtype=float) * sc.sample_time_s
    ref = quintic_deg(sc.reference, t) * (np.pi / 180 * sc.kinematics.lever_arm_m)
    stages = np.vstack(stage_times(t, sc.sample_time_s, key.substeps))
    f = np.array(build_time_load(key).map(stages.size)(stages.reshape(1, -1, order="F"), p))
    return np.vstack([t, ref, pressure_noise_mpa(sc), f.reshape(stages.shape, order="F")])


@dataclass(frozen=True)
class Inputs:
    """The numeric inputs of one scenario, as CasADi matrices, and the reference on the grid."""

    p: ca.DM
    cols: ca.DM
    lim: ca.DM
    t_s: NDArray[np.float64]
    phi_d_deg: NDArray[np.float64]
    t_ref_s: float | None
    arrays: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]  # p, cols, lim (column-major)

    @classmethod
    def of(cls, sc: Scenario, key: ModelKey) -> Inputs:
        p = parameter_vector(sc)
        cols = input_columns(sc, key, p)
        phi_d = cols[1] / sc.kinematics.lever_arm_m * (180 / np.pi)
        lim = ca.DM([sc.limits.in_place_low_deg, sc.limits.in_place_high_deg])
        t_ref = reference_entry_s(sc, cols[0], phi_d)
        arrays = (p, np.asfortranarray(cols), np.array([sc.limits.in_place_low_deg, sc.limits.in_place_high_deg]))
        return cls(ca.DM(p), ca.DM(cols), lim, cols[0], phi_d, t_ref, arrays)


@dataclass(frozen=True)
class _Derivatives:
    jacobian: ca.Function
    gradient: ca.Function
    native_jacobian: NativeFunction | None
    native_gradient: NativeFunction | None


class CompiledModel:
    """The rollout, its exact gradients and batch evaluation for one `ModelKey`.

    Compiled functions (inputs `g[ng], p[np], cols[6 x (N+1)], lim[2] = (in-place low, high)`):
    `rollout -> (summary, Y)`, `summary -> summary` (no trajectories: for batches),
    `jacobian -> (signals, J[3 x ng])` and `gradient -> (rmse_deg, d rmse_deg / d g [ng])`
    (the optimiser's objective, one adjoint seed), `summary` as `models.metrics.SUMMARY`.

    The loop runs `fast` (the sample step with its gain/parameter-only part `d = pre(g, p)`
    computed once, see `tuner.steps`) over blocks of `BLOCK` samples unrolled into one SX
    function, chained by `mapaccum` over the blocks: no per-sample copies of g, p or of the
    state, and no per-sample call.

    Gradients use a hand-rolled discrete adjoint: the forward loop keeps the state at every block
    boundary; then each block's vector-Jacobian product (SX reverse mode of the unrolled block:
    its forward intermediates are computed once and reused by the backward sweep) runs backwards
    in time in a second `mapaccum`. That is exact (the same arithmetic as CasADi's reverse mode)
    and costs a small multiple of one rollout, where differentiating through `mapaccum` directly
    costs ~10x. The gain derivative is accumulated on `d` and mapped to `g` once at the end.
    """

    def __init__(self, key: ModelKey) -> None:
        self.key = key
        st = build_step(key)
        n = key.n_samples + 1
        ncol, ng, np_ = st.step.size1_in(1), st.step.size1_in(2), st.step.size1_in(3)
        g = ca.MX.sym("g", ng)
        p = ca.MX.sym("p", np_)
        cols = ca.MX.sym("cols", ncol, n)
        lim = ca.MX.sym("lim", 2)
        X0 = st.init(g, p, cols[5, 0])
        d = st.pre(g, p)
        plan = _BlockPlan(st.fast, n)
        X_starts, Y = plan.forward(X0, cols, d)
        phi_d = cols[1, :] / p[PLANT_FIELDS.index("r")] * (180 / np.pi)
        rows = key.outputs
        phi = Y[rows.index("phi_deg"), :]
        summary = summary_expr(
            phi, phi_d, Y[rows.index("u"), :], Y[rows.index("xp"), :],
            p[PLANT_FIELDS.index("Qr")], lim[0], lim[1],
        )
        args, names = [g, p, cols, lim], ["g", "p", "cols", "lim"]
        rollout = ca.Function("rollout", args, [summary, Y], names, ["summary", "Y"])
        summary_fn = ca.Function("summary", args, [summary], names, ["summary"])

        # Signals of the angle trajectory and their derivatives with respect to it (n x 3).
        phi_s, phi_d_s = ca.MX.sym("phi", 1, n), ca.MX.sym("phi_d", 1, n)
        sig = ca.vertcat(ca.sqrt(ca.sumsqr(phi_s - phi_d_s) / n), ca.mmax(phi_s), phi_s[n - 1])
        sig_fn = ca.Function("sig", [phi_s, phi_d_s], [sig, ca.jacobian(sig, phi_s).T])
        signals, phi_bar = sig_fn(phi, phi_d)
        dX0_dg, dd_dg = ca.jacobian(X0, g), ca.jacobian(d, g)  # X0 and d carry the gains

        def gain_derivative(seeds: ca.MX) -> ca.MX:
            """`seeds` (n x k) on the angle samples -> the gain derivative (k x ng)."""
            lam0, d_bar = plan.adjoint(X_starts, cols, seeds, d, rows.index("phi_deg"))
            return d_bar.T @ dd_dg + lam0.T @ dX0_dg

        jacobian = ca.Function("jacobian", args, [signals, gain_derivative(phi_bar)], names, ["signals", "J"])
        grad = gain_derivative(phi_bar[:, 0]).T
        gradient = ca.Function("gradient", args, [signals[0], grad], names, ["rmse_deg", "grad"])
        name = f"loop_{key.controller}"
        # Simulation first (seconds to compile); the derivatives, whose code is several times
        # larger, in a second library compiled on first use or in the background (`prefetch`).
        lib = compile_library(f"{name}_sim", [rollout, summary_fn])
        if lib is None:  # no compiler: the CasADi virtual machine
            self.rollout, self.summary = rollout, summary_fn
            self._native: NativeFunction | None = None
        else:
            self.rollout, self.summary = ca.external("rollout", str(lib)), ca.external("summary", str(lib))
            self._native = NativeFunction(lib, summary_fn)
        self._deriv_functions = (f"{name}_grad", [jacobian, gradient])
        self._derivs: Future[_Derivatives] | None = None
        self._maps: dict[int, ca.Function] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(BATCH_THREADS, thread_name_prefix="rollout")

    def prefetch_derivatives(self) -> None:
        """Start compiling the gradient functions in the background (returns at once)."""
        with self._lock:
            if self._derivs is None:
                self._derivs = ThreadPoolExecutor(1, thread_name_prefix="compile").submit(self._build_derivatives)

    def _build_derivatives(self) -> _Derivatives:
        name, fns = self._deriv_functions
        lib = compile_library(name, fns, "-O1")  # -O1: as fast as -O2 here (measured), half the compile time
        if lib is None:
            return _Derivatives(fns[0], fns[1], None, None)
        jac, grad = (ca.external(f.name(), str(lib)) for f in fns)
        return _Derivatives(jac, grad, NativeFunction(lib, fns[0]), NativeFunction(lib, fns[1]))

    def _d(self) -> _Derivatives:
        self.prefetch_derivatives()
        assert self._derivs is not None
        return self._derivs.result()

    @property
    def jacobian(self) -> ca.Function:
        return self._d().jacobian

    @property
    def gradient(self) -> ca.Function:
        return self._d().gradient

    def jacobian_of(self, g: NDArray[np.float64], inputs: Inputs) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(signals [3], J [3 x ng]) of one gain vector."""
        d = self._d()
        if d.native_jacobian is None:
            sd, Jd = d.jacobian(g, inputs.p, inputs.cols, inputs.lim)
            return np.array(sd).ravel(), np.array(Jd)
        s, J = d.native_jacobian(g, *inputs.arrays)
        return s.ravel(), J

    def gradient_of(self, g: NDArray[np.float64], inputs: Inputs) -> tuple[float, NDArray[np.float64]]:
        """(rmse_deg, d rmse_deg / d g [ng]) of one gain vector."""
        d = self._d()
        if d.native_gradient is None:
            fd, dfd = d.gradient(g, inputs.p, inputs.cols, inputs.lim)
            return float(fd), np.array(dfd).ravel()
        f, df = d.native_gradient(g, *inputs.arrays)
        return float(f.ravel()[0]), df.ravel()

    def _serial_map(self, size: int) -> ca.Function:
        with self._lock:
            if size not in self._maps:
                self._maps[size] = self.summary.map("summaries", "serial", size, [1, 2, 3], [])
            return self._maps[size]

    def summary_of(self, g: NDArray[np.float64], inputs: Inputs) -> NDArray[np.float64]:
        """`summary` of one gain vector (the direct native call when compiled)."""
        if self._native is None:
            return np.array(self.summary(g, inputs.p, inputs.cols, inputs.lim)).ravel()
        return self._native(g, *inputs.arrays)[0].ravel()

    def summaries(self, G: NDArray[np.float64], inputs: Inputs, threads: int = BATCH_THREADS) -> NDArray[np.float64]:
        """`summary` of every gain column of `G` (ng x B) -> (len(SUMMARY), B), split over
        `threads` (at most 2) threads; the compiled code runs without the GIL."""
        B = G.shape[1]
        parts = [c for c in np.array_split(np.arange(B), max(1, min(threads, BATCH_THREADS))) if c.size]
        if self._native is None:
            i = inputs
            jobs = [self._pool.submit(self._serial_map(c.size), ca.DM(G[:, c]), i.p, i.cols, i.lim) for c in parts]
            return np.hstack([np.array(j.result()) for j in jobs])

        def run(cols: NDArray[np.int64]) -> NDArray[np.float64]:
            return np.column_stack([self.summary_of(G[:, k], inputs) for k in cols])

        return np.hstack([j.result() for j in [self._pool.submit(run, c) for c in parts]])


class _BlockPlan:
    """The N samples as `m` blocks of `BLOCK` unrolled steps followed by one block of the rest."""

    def __init__(self, fast: ca.Function, n: int) -> None:
        self.fast, self.n = fast, n
        self.m, self.rest = divmod(n, BLOCK)
        self.split = self.m * BLOCK  # samples [0, split) in full blocks, [split, n) in the rest
        self._full = _unrolled(fast, BLOCK) if self.m else None
        self._last = _unrolled(fast, self.rest) if self.rest else None

    def forward(self, X0: ca.MX, cols: ca.MX, d: ca.MX) -> tuple[ca.MX, ca.MX]:
        """(state at the start of every block [nx x blocks], outputs Y [ny x n])."""
        starts, parts, x = [X0], [], X0
        if self._full is not None:
            loop = self._full.mapaccum("loop", self.m, {"base": MAPACCUM_BASE})
            ends, Yf = loop(X0, cols[:, : self.split], d)
            parts.append(Yf)
            starts.append(ends)
            x = ends[:, self.m - 1]
        if self._last is not None:
            _, Yr = self._last(x, cols[:, self.split :], d)
            parts.append(Yr)
        return ca.horzcat(*starts)[:, : self.m + (self.rest > 0)], ca.horzcat(*parts)

    def adjoint(self, starts: ca.MX, cols: ca.MX, seeds: ca.MX, d: ca.MX, row: int) -> tuple[ca.MX, ca.MX]:
        """Adjoint of the loop for `seeds` (n x k) on output row `row`: (dL/dX0 [nx x k], dL/dd [nd x k])."""
        k = seeds.size2()
        nx = self.fast.size1_in(0)
        lam = ca.MX.zeros(nx, k)
        d_bar = ca.MX.zeros(self.fast.size1_in(2), k)
        sc = ca.vertcat(cols, seeds.T)  # (ncol + k) x n
        if self._last is not None:
            adj = _block_adjoint(self.fast, self.rest, k, row)
            lam, db = adj(lam, starts[:, self.m], sc[:, self.split :], d)
            d_bar = d_bar + db
        if self._full is not None:
            adj = _block_adjoint(self.fast, BLOCK, k, row)
            back = list(range(self.m - 1, -1, -1))
            sc_blocks = ca.reshape(sc[:, : self.split], sc.size1() * BLOCK, self.m)[:, back]
            sc_back = ca.reshape(sc_blocks, sc.size1(), self.split)
            lams, dbs = adj.mapaccum("adjoint", self.m, {"base": MAPACCUM_BASE})(lam, starts[:, back], sc_back, d)
            lam = lams[:, (self.m - 1) * k :]
            nd = d_bar.size1()
            d_bar = d_bar + ca.reshape(ca.sum2(ca.reshape(dbs, nd * k, self.m)), nd, k)
        return lam, d_bar


def _unrolled(fast: ca.Function, k: int) -> ca.Function:
    """`k` samples of `fast` as one SX function: (X, cols[ncol x k], d) -> (X_k, Y[ny x k])."""
    X, cols, d = ca.SX.sym("X", fast.size1_in(0)), ca.SX.sym("cols", fast.size1_in(1), k), ca.SX.sym("d", fast.size1_in(2))
    x, ys = X, []
    for j in range(k):
        x, y = fast(x, cols[:, j], d)
        ys.append(y)
    return ca.Function(f"block{k}", [X, cols, d], [x, ca.horzcat(*ys)], ["X", "cols", "d"], ["X_end", "Y"])


def _block_adjoint(fast: ca.Function, k: int, nsig: int, row: int) -> ca.Function:
    """Reverse mode of `k` unrolled samples for `nsig` seeds on output row `row`:
    `(lam[nx x nsig], X, [cols; seeds][(ncol + nsig) x k], d) -> (lam_start, d_bar[nd x nsig])`,
    `lam` the adjoint of the block's final state, `seeds` those of its `k` output samples."""
    block = _unrolled(fast, k)
    X, cols, d = block.sx_in()
    X_end, Y = block(X, cols, d)
    lam = ca.SX.sym("lam", X.numel(), nsig)
    seeds = ca.SX.sym("seeds", nsig, k)
    out = ca.vertcat(X_end, ca.vec(Y[row, :]))
    wrt = ca.vertcat(X, d)
    bars = [ca.jtimes(out, wrt, ca.vertcat(lam[:, j], seeds[j, :].T), True) for j in range(nsig)]
    bar = ca.cse(ca.horzcat(*bars))
    nx = X.numel()
    return ca.Function(
        f"adjoint{k}x{nsig}", [lam, X, ca.vertcat(cols, seeds), d], [bar[:nx, :], bar[nx:, :]],
        ["lam", "X", "cols_seeds", "d"], ["lam_start", "d_bar"],
    )


@functools.lru_cache(maxsize=32)
def compiled(key: ModelKey) -> CompiledModel:
    """The compiled model of a structure (built once per process, compiled once per machine)."""
    return CompiledModel(key)
