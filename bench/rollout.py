"""Benchmark of the physics core on paper-30m with the paper's experimental gains.

Times, in one run on this machine: one compiled rollout (with and without trajectories), one
exact gradient of rmse_deg (the optimiser's objective) and one exact Jacobian of (rmse, max
angle, final angle) w.r.t. all gains, batch throughput on 1 and 2
threads, and the same model as four per-sample loops with the controller held per sample:
a straightforward NumPy-array loop (bench/numpy_loop.py: array state, array RHS, array RK4 with
the same substep count) and the same RHS under scipy `solve_ivp`, and the independent
pure-Python scalar loop (tests/reference_model.py, `math` on floats, same RK4) and its
`solve_ivp` variant. Prints the ratios, and each comparator's rmse_deg next to the compiled
one's (they simulate the same model). Run: `.venv/bin/python -m bench.rollout [--repeat N]`.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

import tuner
from bench.numpy_loop import simulate_numpy
from models.metrics import SUMMARY
from models.scenario import preset
from tests.reference_model import simulate_reference
from tuner.gains import gain_vector, parse_gains
from tuner.rollout import DEFAULT_SUBSTEPS
from tuner.simulate import prepare

R = TypeVar("R")


def best_of_with_result(fn: Callable[[], R], repeat: int) -> tuple[float, R]:
    """Best wall time of ``repeat`` calls after one warm-up call, and the last call's result."""
    result = fn()  # warm
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result


def best_of(fn: Callable[[], object], repeat: int) -> float:
    return best_of_with_result(fn, repeat)[0]


def median_of_3(fn: Callable[[], dict[str, Any]]) -> tuple[float, dict[str, Any]]:
    """Median over 3 rounds of (warm-up + 1 timed call): for the slow per-sample loops."""
    runs = [best_of_with_result(fn, 1) for _ in range(3)]
    return statistics.median(t for t, _ in runs), runs[-1][1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args()

    sc = preset("paper-30m")
    gains = parse_gains("absmc", tuner.PAPER_EXPERIMENT_GAINS)
    prep = prepare(sc, "absmc")
    m, i = prep.model, prep.inputs
    g = gain_vector("absmc", gains)
    G = np.column_stack([g * (1 + 0.01 * k) for k in range(args.batch)])

    t_roll, (summary, _) = best_of_with_result(lambda: m.rollout(g, i.p, i.cols, i.lim), args.repeat)
    t_sum = best_of(lambda: m.summary_of(g, i), args.repeat)  # direct native call: the tuner's path
    t_grad = best_of(lambda: m.gradient_of(g, i), max(3, args.repeat // 4))
    t_jac = best_of(lambda: m.jacobian_of(g, i), max(3, args.repeat // 4))
    t_b1 = best_of(lambda: m.summaries(G, i, threads=1), 3) / args.batch
    t_b2 = best_of(lambda: m.summaries(G, i, threads=2), 3) / args.batch
    doc = sc.document()
    t_arr, r_arr = median_of_3(lambda: simulate_numpy(doc, gains, substeps=DEFAULT_SUBSTEPS))
    t_arr_ivp, r_arr_ivp = best_of_with_result(lambda: simulate_numpy(doc, gains, integrator="solve_ivp"), 1)
    t_np, r_np = median_of_3(lambda: simulate_reference(doc, gains, substeps=DEFAULT_SUBSTEPS))
    t_ivp, r_ivp = best_of_with_result(lambda: simulate_reference(doc, gains, integrator="solve_ivp"), 1)
    rmse_c = float(summary[SUMMARY.index("rmse_deg")])

    def slower(t: float, target: int) -> str:
        return f"{t / t_sum:.0f}x slower than one compiled rollout (target >= {target})"

    rows: list[tuple[str, float, str, float | None]] = [
        ("compiled rollout -> metrics (native call)", t_sum, "the base of the ratios", rmse_c),
        ("compiled rollout + trajectories (CasADi call)", t_roll, "", rmse_c),
        ("exact gradient, d rmse / d 11 gains", t_grad, f"{t_grad / t_sum:.2f}x one rollout (target <= 4)", None),
        ("exact Jacobian, 3 signals x 11 gains", t_jac, f"{t_jac / t_sum:.2f}x one rollout", None),
        ("batch, 1 thread, per rollout", t_b1, "", None),
        ("batch, 2 threads, per rollout", t_b2, f"throughput {t_b1 / t_b2:.2f}x single-core (target >= 1.6)", None),
        ("NumPy-array per-sample loop (bench/numpy_loop.py)", t_arr, slower(t_arr, 300), r_arr["metrics"]["rmse_deg"]),
        ("scipy solve_ivp, NumPy-array RHS", t_arr_ivp, slower(t_arr_ivp, 1000), r_arr_ivp["metrics"]["rmse_deg"]),
        ("pure-Python scalar loop (tests/reference_model.py)", t_np, slower(t_np, 300), r_np["metrics"]["rmse_deg"]),
        ("scipy solve_ivp, pure-Python scalar RHS", t_ivp, slower(t_ivp, 1000), r_ivp["metrics"]["rmse_deg"]),
    ]
    print(f"paper-30m, experimental gains, {sc.n_samples + 1} samples, RK4 substeps {DEFAULT_SUBSTEPS}")
    print(f"{'what':<52} {'time':>12}  {'rmse_deg':>12} {'vs compiled':>11}  ratio")
    for name, t, note, rmse in rows:
        err = f"{'':>24}" if rmse is None else f"{rmse:>12.9f} {rmse / rmse_c - 1:>+11.1e}"
        print(f"{name:<52} {t * 1e3:>9.3f} ms  {err}  {note}")

if __name__ == "__main__":
    main()
