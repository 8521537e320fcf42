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
from concurrent.futures import ThreadPoolExecutor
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
from tuner.compile import compile_functions
from tuner.steps import ModelKey, build_step, build_time_load

SIGNALS = ("rmse_deg", "max_deg", "final_deg")
DEFAULT_SUBSTEPS = 2
BATCH_THREADS = 2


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

    @classmethod
    def of(cls, sc: Scenario, key: ModelKey) -> Inputs:
        p = parameter_vector(sc)
        cols = input_columns(sc, key, p)
        phi_d = cols[1] / sc.kinematics.lever_arm_m * (180 / np.pi)
        lim = ca.DM([sc.limits.in_place_low_deg, sc.limits.in_place_high_deg])
        t_ref = reference_entry_s(sc, cols[0], phi_d)
        return cls(ca.DM(p), ca.DM(cols), lim, cols[0], phi_d, t_ref)


class CompiledModel:
    """The rollout, its exact gradients and batch evaluation for one `ModelKey`.

    Compiled functions (inputs `g[ng], p[np], cols[6 x (N+1)], lim[2] = (in-place low, high)`):
    `rollout -> (summary, Y)`, `summary -> summary` (no trajectories: for batches) and
    `jacobian -> (signals, J[3 x ng])`, `summary` as `models.metrics.SUMMARY`.

    Gradients use a hand-rolled discrete adjoint: the forward loop keeps the state at every
    sample, then `step`'s vector-Jacobian product (SX, 3 seeds at once) runs backwards in time in
    a second `mapaccum`. That is exact (the same arithmetic as CasADi's reverse mode) and costs a
    small multiple of one rollout, where differentiating through `mapaccum` directly costs ~10x.
    """

    def __init__(self, key: ModelKey) -> None:
        self.key = key
        step, init = build_step(key)
        n = key.n_samples + 1
        nx, ng, np_ = step.size1_in(0), step.size1_in(2), step.size1_in(3)
        g = ca.MX.sym("g", ng)
        p = ca.MX.sym("p", np_)
        cols = ca.MX.sym("cols", step.size1_in(1), n)
        lim = ca.MX.sym("lim", 2)
        X0 = init(g, p, cols[5, 0])
        Xs, Y = step.mapaccum("loop", n)(X0, cols, g, p)
        phi_d = cols[1, :] / p[PLANT_FIELDS.index("r")] * (180 / np.pi)
        rows = key.outputs
        summary = summary_expr(
            Y[rows.index("phi_deg"), :], phi_d, Y[rows.index("u"), :], Y[rows.index("xp"), :],
            p[PLANT_FIELDS.index("Qr")], lim[0], lim[1],
        )
        args, names = [g, p, cols, lim], ["g", "p", "cols", "lim"]
        rollout = ca.Function("rollout", args, [summary, Y], names, ["summary", "Y"])
        summary_fn = ca.Function("summary", args, [summary], names, ["summary"])

        # Signals of the angle trajectory and their derivatives with respect to it (n x 3).
        phi_s, phi_d_s = ca.MX.sym("phi", 1, n), ca.MX.sym("phi_d", 1, n)
        sig = ca.vertcat(ca.sqrt(ca.sumsqr(phi_s - phi_d_s) / n), ca.mmax(phi_s), phi_s[n - 1])
        sig_fn = ca.Function("sig", [phi_s, phi_d_s], [sig, ca.jacobian(sig, phi_s).T])
        signals, phi_bar = sig_fn(Y[rows.index("phi_deg"), :], phi_d)

        # Adjoint: lam_k = dX_{k+1}/dX_k^T lam_{k+1} + dy_k/dX_k^T ybar_k, gbar += the same in g.
        nsig = len(SIGNALS)
        Xk, ck, gk, pk = step.sx_in()
        Xn, yk = step(Xk, ck, gk, pk)
        lam = ca.SX.sym("lam", nx, nsig)
        seed_phi = ca.SX.sym("seed_phi", 1, nsig)  # seeds on the angle row of y
        ybar = ca.vertcat(seed_phi, ca.SX.zeros(yk.numel() - 1, nsig))
        out = ca.vertcat(Xn, yk)
        seed = ca.vertcat(lam, ybar)
        lam_prev = ca.horzcat(*[ca.jtimes(out, Xk, seed[:, j], True) for j in range(nsig)])
        g_bar = ca.horzcat(*[ca.jtimes(out, gk, seed[:, j], True) for j in range(nsig)])
        adj = ca.Function(
            "adj", [lam, ca.vertcat(Xk, ck), seed_phi, gk, pk], [ca.cse(lam_prev), ca.cse(ca.vec(g_bar))]
        )
        back = list(range(n - 1, -1, -1))
        X_start = ca.horzcat(X0, Xs[:, : n - 1])
        xc = ca.vertcat(X_start, cols)[:, back]
        seeds = ca.reshape(phi_bar[back, :].T, 1, nsig * n)
        lams, gbars = adj.mapaccum("adjoint", n)(ca.MX.zeros(nx, nsig), xc, seeds, g, p)
        lam0 = lams[:, (n - 1) * nsig :]
        # X0 depends on g through the controller's initial state.
        J = ca.reshape(ca.sum2(gbars), ng, nsig).T + lam0.T @ ca.jacobian(X0, g)
        jacobian = ca.Function("jacobian", args, [signals, J], names, ["signals", "J"])
        name = f"loop_{key.controller}"
        self.rollout, self.summary, self.jacobian = compile_functions(name, [rollout, summary_fn, jacobian])
        self._maps: dict[int, ca.Function] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(BATCH_THREADS, thread_name_prefix="rollout")

    def _serial_map(self, size: int) -> ca.Function:
        with self._lock:
            if size not in self._maps:
                self._maps[size] = self.summary.map("summaries", "serial", size, [1, 2, 3], [])
            return self._maps[size]

    def summaries(
        self, G: NDArray[np.float64], p: ca.DM, cols: ca.DM, lim: ca.DM, threads: int = BATCH_THREADS
    ) -> NDArray[np.float64]:
        """`summary` of every gain column of `G` (ng x B) -> (len(SUMMARY), B), split over
        `threads` (at most 2) threads; CasADi releases the GIL inside compiled code."""
        B = G.shape[1]
        parts = [c for c in np.array_split(np.arange(B), max(1, min(threads, BATCH_THREADS))) if c.size]
        jobs = [self._pool.submit(self._serial_map(c.size), ca.DM(G[:, c]), p, cols, lim) for c in parts]
        return np.hstack([np.array(j.result()) for j in jobs])


@functools.lru_cache(maxsize=32)
def compiled(key: ModelKey) -> CompiledModel:
    """The compiled model of a structure (built once per process, compiled once per machine)."""
    return CompiledModel(key)
