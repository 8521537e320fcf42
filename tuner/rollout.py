"""The whole closed loop over a scenario, built once per model structure, compiled, and reused
for simulation, gradients and batches.

    rollout(g[ng], p[np], cols[6 x (N+1)], lim[2]) -> (summary[9], Y[ny x (N+1)])
    jacobian(g, p, cols, lim)                       -> (signals[3], J[3 x ng])
    signals = (rmse_deg, max_deg, final_deg) on the true angle at the N+1 samples

`Y` rows are `ModelKey.outputs` (angle, control, measurements, plant state, diagnostics).
The loop is `step.mapaccum(N+1)` over the symbolic sample step of `tuner.steps`.
"""

from __future__ import annotations

import ctypes
import functools
import threading
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from models.design import DesignModel
from models.metrics import (
    ACCUMULATORS,
    SUMMARY,
    reference_entry_s,
    summary_finish,
)
from models.plant import PLANT_FIELDS, PlantStructure, plant_parameters, stage_times
from models.reference import quintic_deg
from models.scenario import Scenario
from models.sensors import SensorStructure, pressure_noise_mpa, sensor_parameters
from tuner.compile import (
    DERIVATIVE_OPT,
    KeyLocks,
    NativeFunction,
    cached_library,
    compile_library,
    in_background,
    record_library,
)
from tuner.lanes import LaneModel, lane_model
from tuner.steps import (
    NOISE_ROW,
    ModelKey,
    accumulating,
    build_step,
    build_time_load,
    evaluate_elementwise,
    loop_start,
)

SIGNALS = ("rmse_deg", "max_deg", "final_deg")
DEFAULT_SUBSTEPS = 2
BATCH_THREADS = 2
BLOCK = 8  # samples unrolled into one compiled SX block at the default substeps


def block_samples(substeps: int) -> int:
    """Samples unrolled per block: `BLOCK` at the default substeps, fewer at more substeps, so that a
    block holds about as many RK4 steps whatever the substeps (the C, and the compiler's time, grow
    with the steps in a block: at 8 substeps and 8 samples per block a model took ~85 s to compile
    on a loaded 2-core machine, against ~13 s at 2)."""
    return max(1, BLOCK * DEFAULT_SUBSTEPS // max(substeps, 1))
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
    return np.vstack([t, ref, pressure_noise_mpa(sc), time_loads(key, stages, p)])


def time_loads(key: ModelKey, stages: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
    """The time-only load [N] at every stage time of `stages` (the `build_time_load` expression):
    compiled without fused multiply-adds (the virtual machine's values bit for bit), else the
    NumPy interpreter of the same instructions, else CasADi's map (~0.1 s)."""
    native = _time_load_native(key)
    if native is not None:
        return native(stages, p)
    time_load = build_time_load(key)
    fast = evaluate_elementwise(time_load, [[stages], list(p)])
    if fast is not None:
        return np.broadcast_to(np.asarray(fast[0], dtype=float), stages.shape)
    return np.array(time_load.map(stages.size)(stages.reshape(1, -1, order="F"), p)).reshape(stages.shape, order="F")


# A plain C loop over the compiled scalar `time_load` (one call per time, `p` passed once): a
# CasADi `map` would copy `p` once per time first (a repmat of n x len(p) values).
_TIME_LOAD_LOOP = r"""
#define TL_MAX 64
int time_loads_loop(const casadi_real* t, const casadi_real* p, casadi_real* out, long long n) {
  const casadi_real* arg[TL_MAX]; casadi_real* res[TL_MAX]; casadi_int iw[TL_MAX]; casadi_real w[TL_MAX];
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  long long i;
  if (time_load_work(&sz_arg, &sz_res, &sz_iw, &sz_w) || sz_arg > TL_MAX || sz_res > TL_MAX || sz_iw > TL_MAX || sz_w > TL_MAX) return 2;
  for (i = 0; i < n; ++i) {
    arg[0] = t + i;
    arg[1] = p;
    res[0] = out + i;
    if (time_load(arg, res, iw, w, 0)) return 1;
  }
  return 0;
}
"""


class _TimeLoadLoop:
    """`time_loads_loop` of a compiled library through ctypes (the GIL is released while it runs)."""

    def __init__(self, lib: Path) -> None:
        self._dll = ctypes.CDLL(str(lib))
        self._f = self._dll.time_loads_loop
        self._f.restype = ctypes.c_int
        self._f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_longlong]

    def __call__(self, t: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
        t = np.ascontiguousarray(t, dtype=np.float64)
        p = np.ascontiguousarray(p, dtype=np.float64)
        out = np.empty_like(t)
        if self._f(t.ctypes.data, p.ctypes.data, out.ctypes.data, t.size) != 0:
            raise RuntimeError("native call time_loads_loop failed")
        return out


@functools.lru_cache(maxsize=64)
def _time_load_native(key: ModelKey) -> _TimeLoadLoop | None:
    """The time load as a compiled loop over any number of times (cached on disk and in the index)."""
    name, structure = "time_loads", f"{key.plant!r} {key.n_params} loop"
    lib = cached_library(name, structure)
    if lib is None:
        lib = compile_library(name, [build_time_load(key)], ("-ffp-contract=off",), _TIME_LOAD_LOOP)
        if lib is None:
            return None
        record_library(name, structure, lib)
    return _TimeLoadLoop(lib)


@dataclass(frozen=True)
class Inputs:
    """The numeric inputs of one scenario (`arrays`: p, cols, lim as column-major NumPy arrays,
    what the native calls take; `p`, `cols`, `lim`: the same as CasADi matrices, made on first
    use for CasADi's own calls) and the reference on the grid."""

    t_s: NDArray[np.float64]
    phi_d_deg: NDArray[np.float64]
    t_ref_s: float | None
    arrays: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]  # p, cols, lim (column-major)

    @functools.cached_property
    def p(self) -> ca.DM:
        return ca.DM(self.arrays[0])

    @functools.cached_property
    def cols(self) -> ca.DM:
        return ca.DM(self.arrays[1])

    @functools.cached_property
    def lim(self) -> ca.DM:
        return ca.DM(self.arrays[2])

    @classmethod
    def of(cls, sc: Scenario, key: ModelKey) -> Inputs:
        p = parameter_vector(sc)
        cols = input_columns(sc, key, p)
        phi_d = cols[1] / sc.kinematics.lever_arm_m * (180 / np.pi)
        lim = np.array([sc.limits.in_place_low_deg, sc.limits.in_place_high_deg])
        t_ref = reference_entry_s(sc, cols[0], phi_d)
        arrays = (p, np.asfortranarray(cols), lim)
        return cls(cols[0], phi_d, t_ref, arrays)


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
    state, and no per-sample call. The loop state carries the metric accumulators of
    `models.metrics` (`summary` forms no trajectory at all).

    Gradients use a hand-rolled discrete adjoint: the forward loop keeps the state at every block
    boundary; then each block's vector-Jacobian product (SX reverse mode of the unrolled block:
    its forward intermediates are computed once and reused by the backward sweep, the seeds of
    the signals formed in the block from its angle samples) runs backwards in time in a second
    `mapaccum`. That is exact (the same arithmetic as CasADi's reverse mode) and costs ~3.5
    rollouts, where differentiating through `mapaccum` directly costs ~10x. The gain derivative
    is accumulated on the gain-dependent entries of `d` and mapped to `g` once at the end.
    """

    def __init__(self, key: ModelKey, compile_missing: bool = True) -> None:
        """`compile_missing=False`: CasADi's virtual machine, nothing compiled or loaded (for a
        few runs, e.g. a convergence check at finer substeps: see `for_runs`)."""
        self.key = key
        name = f"loop_{key.controller}"
        # Simulation first (seconds to compile); the derivatives, whose code is several times
        # larger, in a second library compiled on first use or in the background (`prefetch`).
        # A structure compiled before is loaded from the cache index without building its graphs.
        sim_name, self._structure = f"{name}_sim", repr(key)
        lib = cached_library(sim_name, self._structure) if compile_missing else None
        if lib is None and compile_missing:
            rollout, summary_fn, _ = self._graph
            lib = compile_library(sim_name, [rollout, summary_fn])
            if lib is not None:
                record_library(sim_name, self._structure, lib)
        self.library: Path | None = lib
        """The compiled simulation library (`name-<hash of the C and flags>.so`), None on CasADi's
        virtual machine."""
        if lib is None:  # no compiler: the CasADi virtual machine
            self.rollout, self.summary, _ = self._graph
            self._native: NativeFunction | None = None
            self._native_rollout: NativeFunction | None = None
        else:
            self.rollout = ca.external("rollout", str(lib))
            self.summary = ca.external("summary", str(lib))  # `summary_of` calls `_native`
            self._native = NativeFunction(lib, self.summary)
            self._native_rollout = NativeFunction(lib, self.rollout)
        self._deriv_name = f"{name}_grad"
        self._derivs: Future[_Derivatives] | None = None
        self._maps: dict[int, ca.Function] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(BATCH_THREADS, thread_name_prefix="rollout")

    @functools.cached_property
    def _graph(self) -> tuple[ca.Function, ca.Function, Callable[[], list[ca.Function]]]:
        """The CasADi graphs: (rollout, summary, derivative_functions() -> [jacobian, gradient])."""
        key = self.key
        st = build_step(key)
        n = key.n_samples + 1
        ncol, ng, np_ = st.step.size1_in(1), st.step.size1_in(2), st.step.size1_in(3)
        g = ca.MX.sym("g", ng)
        p = ca.MX.sym("p", np_)
        cols = ca.MX.sym("cols", ncol, n)
        lim = ca.MX.sym("lim", 2)
        X0 = st.init(g, p, cols[NOISE_ROW, 0])
        d = st.pre(g, p)
        rows = key.outputs
        # The simulation: the loop state carries the summary accumulators (no trajectory pass).
        acc_step = accumulating(st.fast, rows)
        r = p[PLANT_FIELDS.index("r")]
        Xa0, da = loop_start(X0, d, p, lim)
        block = block_samples(key.substeps)
        _, Y, Xa_end = _BlockPlan(acc_step, n, block=block).forward(Xa0, cols, da)
        assert Y is not None
        starts, _, Xa_end_only = _BlockPlan(acc_step, n, outputs=False, block=block).forward(Xa0, cols, da)
        args, names = [g, p, cols, lim], ["g", "p", "cols", "lim"]
        summary = summary_finish(ca.vertsplit(Xa_end[X0.numel() :]))
        rollout = ca.Function("rollout", args, [summary, Y], names, ["summary", "Y"])
        summary_only = summary_finish(ca.vertsplit(Xa_end_only[X0.numel() :]))
        summary_fn = ca.Function("summary", args, [summary_only], names, ["summary"])

        # The derivatives: the signals from the accumulators, and the adjoint of the plain loop
        # from the states kept at every block start (their first nx rows), its cotangent seeds on
        # the angle samples formed inside each block (see `_block_adjoint`). Built on first use
        # (seconds of graph building, which a model used only to simulate never pays).

        def derivative_functions() -> list[ca.Function]:
            nx = X0.numel()
            acc = dict(zip(ACCUMULATORS, ca.vertsplit(Xa_end_only[nx:]), strict=True))
            signals = summary_only[[SUMMARY.index(s) for s in SIGNALS]]
            aux = ca.vertcat(1 / (n * signals[0]), acc["t_max_phi"], cols[0, n - 1], 180 / np.pi / r)
            plan = _BlockPlan(st.fast, n, block=block)
            dX0_dg, dd_dg = ca.jacobian(X0, g), ca.jacobian(d, g)  # X0 and d carry the gains
            # Only the entries of d that depend on the gains need adjoints (15 of 44 for the ABSMC):
            # the reverse sweep skips the accumulation into plant-parameter entries.
            d_rows = sorted(set(dd_dg.sparsity().row()))

            def gain_derivative(nsig: int) -> ca.MX:
                """The derivative of the first `nsig` signals w.r.t. the gains (nsig x ng)."""
                lam0, d_bar = plan.adjoint(starts[:nx, :], cols, d, aux, nsig, rows.index("phi_deg"), d_rows)
                return d_bar.T @ dd_dg[d_rows, :] + lam0.T @ dX0_dg

            jacobian = ca.Function("jacobian", args, [signals, gain_derivative(3)], names, ["signals", "J"])
            grad = gain_derivative(1).T
            gradient = ca.Function("gradient", args, [signals[0], grad], names, ["rmse_deg", "grad"])
            return [jacobian, gradient]

        return rollout, summary_fn, derivative_functions

    def prefetch_derivatives(self) -> None:
        """Start building and compiling the gradient functions in the background (returns at once)."""
        with self._lock:
            if self._derivs is None:
                self._derivs = ThreadPoolExecutor(1, thread_name_prefix="compile").submit(self._build_derivatives)

    def _build_derivatives(self) -> _Derivatives:
        name = self._deriv_name
        lib = cached_library(name, self._structure)
        if lib is None:
            fns = self._graph[2]()
            lib = compile_library(name, fns, opt=DERIVATIVE_OPT)
            if lib is None:
                return _Derivatives(fns[0], fns[1], None, None)
            record_library(name, self._structure, lib)
        jac, grad = (ca.external(f, str(lib)) for f in ("jacobian", "gradient"))
        return _Derivatives(jac, grad, NativeFunction(lib, jac), NativeFunction(lib, grad))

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

    def lanes(self) -> LaneModel | None:
        """The SIMD lane rollout of this structure (`tuner.lanes`), None when lanes are off
        (`TUNER_SIMD=0`, no AVX2, no compiler) or the step cannot run in lanes."""
        return lane_model(self.key) if self._native is not None else None

    def _serial_map(self, size: int) -> ca.Function:
        with self._lock:
            if size not in self._maps:
                self._maps[size] = self.summary.map("summaries", "serial", size, [1, 2, 3], [])
            return self._maps[size]

    def rollout_of(self, g: NDArray[np.float64], inputs: Inputs) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(summary, Y [ny x (N+1)], rows `key.outputs`, C order) of one gain vector: the direct
        native call when compiled (its output buffers are the arrays, no DM conversion)."""
        if self._native_rollout is None:
            summary, Y = self.rollout(g, inputs.p, inputs.cols, inputs.lim)
            return summary.full().ravel(), Y.full()
        out = self._native_rollout(g, *inputs.arrays)
        return out[0].ravel(), np.ascontiguousarray(out[1])

    def summary_of(self, g: NDArray[np.float64], inputs: Inputs) -> NDArray[np.float64]:
        """`summary` of one gain vector (the direct native call when compiled)."""
        if self._native is None:
            return np.array(self.summary(g, inputs.p, inputs.cols, inputs.lim)).ravel()
        return self._native(g, *inputs.arrays)[0].ravel()

    def summaries(
        self, G: NDArray[np.float64], inputs: Inputs, threads: int = BATCH_THREADS, simd: bool | None = None
    ) -> NDArray[np.float64]:
        """`summary` of every gain column of `G` (ng x B) -> (len(SUMMARY), B) on `threads`
        (at most 2) threads; the compiled code runs without the GIL. The threads take the next
        column (or group of SIMD lanes) as they finish one, so a core slowed by other work does
        not hold the batch up. `simd`: the lanes of `tuner.lanes` (default: where enabled,
        `TUNER_SIMD`), else one scalar rollout per column."""
        B = G.shape[1]
        lanes = self.lanes() if simd is None or simd else None
        if lanes is not None:
            return lanes.summaries(G, [inputs] * B, threads)
        if simd:
            raise RuntimeError(f"no SIMD lanes for {self.key}")
        n_threads = max(1, min(threads, BATCH_THREADS, B))
        if self._native is None:
            parts = np.array_split(np.arange(B), n_threads)
            i = inputs
            jobs = [self._pool.submit(self._serial_map(c.size), ca.DM(G[:, c]), i.p, i.cols, i.lim) for c in parts]
            return np.hstack([np.array(j.result()) for j in jobs])
        out = np.empty((len(SUMMARY), B))
        columns = iter(range(B))  # shared: next() on it is atomic under the GIL

        def run() -> None:
            for k in columns:
                out[:, k] = self.summary_of(G[:, k], inputs)

        for job in [self._pool.submit(run) for _ in range(n_threads)]:
            job.result()
        return out


class _BlockPlan:
    """The N samples as `m` blocks of `block` unrolled steps followed by one block of the rest.
    With `outputs=False` the blocks return their final state only (no `Y` is formed or copied
    through the levels of the `mapaccum`: a loop that folds what it needs into its state)."""

    def __init__(self, fast: ca.Function, n: int, outputs: bool = True, block: int = BLOCK) -> None:
        self.fast, self.n, self.outputs, self.block = fast, n, outputs, block
        self.m, self.rest = divmod(n, block)
        self.split = self.m * block  # samples [0, split) in full blocks, [split, n) in the rest

    def forward(self, X0: ca.MX, cols: ca.MX, d: ca.MX) -> tuple[ca.MX, ca.MX | None, ca.MX]:
        """(state at the start of every block [nx x blocks], outputs Y [ny x n] or None, final state)."""
        starts, parts, x = [X0], [], X0
        if self.m:
            loop = _unrolled(self.fast, self.block, self.outputs).mapaccum("loop", self.m, {"base": MAPACCUM_BASE})
            ends, *Yf = loop.call([X0, cols[:, : self.split], d])
            parts += Yf
            starts.append(ends)
            x = ends[:, self.m - 1]
        if self.rest:
            x, *Yr = _unrolled(self.fast, self.rest, self.outputs).call([x, cols[:, self.split :], d])
            parts += Yr
        Y = ca.horzcat(*parts) if self.outputs else None
        return ca.horzcat(*starts)[:, : self.m + (self.rest > 0)], Y, x

    def adjoint(
        self, starts: ca.MX, cols: ca.MX, d: ca.MX, aux: ca.MX, nsig: int, row: int, d_rows: list[int]
    ) -> tuple[ca.MX, ca.MX]:
        """Adjoint of the loop for the first `nsig` signals of `_block_adjoint` on output row `row`
        (`starts`: the state at every block start): (dL/dX0 [nx x nsig], dL/dd[d_rows] [len x nsig])."""
        nx = self.fast.size1_in(0)
        lam = ca.MX.zeros(nx, nsig)
        d_bar = ca.MX.zeros(len(d_rows), nsig)
        if self.rest:
            adj = _block_adjoint(self.fast, self.rest, nsig, row, d_rows)
            lam, db = adj(lam, starts[:, self.m], cols[:, self.split :], d, aux)
            d_bar = d_bar + db
        if self.m:
            adj = _block_adjoint(self.fast, self.block, nsig, row, d_rows)
            back = list(range(self.m - 1, -1, -1))
            nc = cols.size1()
            cols_back = ca.reshape(ca.reshape(cols[:, : self.split], nc * self.block, self.m)[:, back], nc, self.split)
            loop = adj.mapaccum("adjoint", self.m, {"base": MAPACCUM_BASE})
            lams, dbs = loop(lam, starts[:, back], cols_back, d, aux)
            lam = lams[:, (self.m - 1) * nsig :]
            nd = d_bar.size1()
            d_bar = d_bar + ca.reshape(ca.sum2(ca.reshape(dbs, nd * nsig, self.m)), nd, nsig)
        return lam, d_bar


def _unrolled(fast: ca.Function, k: int, outputs: bool = True) -> ca.Function:
    """`k` samples of `fast` as one SX function: (X, cols[ncol x k], d) -> (X_k, Y[ny x k]),
    or -> X_k alone without `outputs`."""
    X, cols, d = ca.SX.sym("X", fast.size1_in(0)), ca.SX.sym("cols", fast.size1_in(1), k), ca.SX.sym("d", fast.size1_in(2))
    x, ys = X, []
    for j in range(k):
        x, y = fast(x, cols[:, j], d)
        ys.append(y)
    if not outputs:
        return ca.Function(f"state_block{k}", [X, cols, d], [x], ["X", "cols", "d"], ["X_end"])
    return ca.Function(f"block{k}", [X, cols, d], [x, ca.horzcat(*ys)], ["X", "cols", "d"], ["X_end", "Y"])


def _block_adjoint(fast: ca.Function, k: int, nsig: int, row: int, d_rows: list[int]) -> ca.Function:
    """Reverse mode of `k` unrolled samples for the first `nsig` of the signals
    (rmse_deg, max_deg, final_deg) of output row `row` (the angle [deg]):
    `(lam[nx x nsig], X, cols[ncol x k], d, aux) -> (lam_start, d_bar[len(d_rows) x nsig])`, the
    adjoints of the state and of the entries `d_rows` of d; `lam` the
    adjoint of the block's final state, `aux = (1/(n rmse), t at the max angle, t of the last
    sample, 180/(pi r))`. The seeds on the block's angle samples are those of the signals:
    `(phi - phi_d)/(n rmse)`, 1 at the max, 1 at the last sample: the gradients of the local terms
    `(phi - phi_d)^2 / (2 n rmse)`, `phi [t == t_max]` and `phi [t == t_last]` (the aux values are
    cotangents, not differentiated)."""
    block = _unrolled(fast, k)
    X, cols, d = block.sx_in()
    aux = ca.SX.sym("aux", 4)
    c_rmse, t_max, t_last, to_deg = ca.vertsplit(aux)
    X_end, Y = block(X, cols, d)
    phi, t = Y[row, :], cols[0, :]
    local = [
        0.5 * c_rmse * ca.sumsqr(phi - cols[1, :] * to_deg),
        ca.sum2(phi * (t == t_max)),
        ca.sum2(phi * (t == t_last)),
    ]
    lam = ca.SX.sym("lam", X.numel(), nsig)
    wrt = ca.vertcat(X, d[d_rows])
    bars = [ca.jtimes(ca.vertcat(X_end, local[j]), wrt, ca.vertcat(lam[:, j], 1), True) for j in range(nsig)]
    bar = ca.cse(ca.horzcat(*bars))
    nx = X.numel()
    return ca.Function(
        f"adjoint{k}x{nsig}", [lam, X, cols, d, aux], [bar[:nx, :], bar[nx:, :]],
        ["lam", "X", "cols", "d", "aux"], ["lam_start", "d_bar"],
    )


def compiled(key: ModelKey) -> CompiledModel:
    """The compiled model of a structure (built once per process, compiled once per machine;
    threads asking for one structure wait for one build)."""
    with _BUILDING(key):
        return _compiled(key)


_BUILDING = KeyLocks()


@functools.lru_cache(maxsize=32)
def _compiled(key: ModelKey) -> CompiledModel:
    return CompiledModel(key)


def build_models(keys: Iterable[ModelKey], threads: int = BATCH_THREADS) -> None:
    """Build (compile, or load from the cache) the models of `keys` and their SIMD lanes,
    `threads` structures at a time: the C compiler runs outside the GIL, so with a cold cache
    the structures of a robust job (a calibrated rig, its corners with another delay or
    latency) compile side by side instead of one after another."""
    todo = list(dict.fromkeys(keys))
    with ThreadPoolExecutor(max(1, min(threads, len(todo))), thread_name_prefix="build") as pool:
        list(pool.map(lambda k: compiled(k).lanes(), todo))


def prefetch_models(keys: Iterable[ModelKey]) -> Future[None]:
    """`build_models` on one background thread, one structure after another: models needed later
    (e.g. a search's fine pick at more substeps) compile while the caller works. Only loads when
    cached."""
    return in_background("prefetch", build_models, list(keys), 1)


def for_runs(key: ModelKey, runs: int) -> CompiledModel:
    """The model of a structure for `runs` rollouts: compiled at the default substeps or when
    compiling pays (more than `INTERPRET_RUNS` runs), else CasADi's virtual machine (~0.1-0.3 s
    per 8 s run, against 10-60 s to compile a structure with 4-32 substeps; used by the
    convergence checks of `tuner.converge`). The choice depends on the call alone, never on
    what the cache holds, so a result does not change with the cache's state (the machine code
    and the virtual machine differ in the last bits where the compiler fuses multiply-adds)."""
    return _interpreted(key) if interprets(key, runs) else compiled(key)


def interprets(key: ModelKey, runs: int | None) -> bool:
    """Whether `for_runs(key, runs)` is the virtual machine (`runs` None: compiled)."""
    return runs is not None and key.substeps != DEFAULT_SUBSTEPS and runs <= INTERPRET_RUNS


INTERPRET_RUNS = 16


@functools.lru_cache(maxsize=16)
def _interpreted(key: ModelKey) -> CompiledModel:
    return CompiledModel(key, compile_missing=False)
