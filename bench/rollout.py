"""Benchmark of the physics core on paper-30m with the paper's experimental gains.

Times, in one run on this machine: one compiled rollout (with and without trajectories), one
exact gradient of rmse_deg (the optimiser's objective) and one exact Jacobian of (rmse, max
angle, final angle) w.r.t. all gains, batch throughput on 1 and 2
threads, and the same model as the independent per-sample NumPy loop (tests/reference_model.py,
RK4 with the same substep count) and as scipy `solve_ivp` with the controller held per sample.
Prints the ratios. Run: `.venv/bin/python -m bench.rollout [--repeat N]`.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np

import tuner
from models.scenario import preset
from tests.reference_model import simulate_reference
from tuner.gains import gain_vector, parse_gains
from tuner.rollout import DEFAULT_SUBSTEPS
from tuner.simulate import prepare


def best_of(fn: Callable[[], object], repeat: int) -> float:
    fn()  # warm
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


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

    t_roll = best_of(lambda: m.rollout(g, i.p, i.cols, i.lim), args.repeat)
    t_sum = best_of(lambda: m.summary(g, i.p, i.cols, i.lim), args.repeat)
    t_grad = best_of(lambda: m.gradient(g, i.p, i.cols, i.lim), max(3, args.repeat // 4))
    t_jac = best_of(lambda: m.jacobian(g, i.p, i.cols, i.lim), max(3, args.repeat // 4))
    t_b1 = best_of(lambda: m.summaries(G, i.p, i.cols, i.lim, threads=1), 3) / args.batch
    t_b2 = best_of(lambda: m.summaries(G, i.p, i.cols, i.lim, threads=2), 3) / args.batch
    doc = sc.document()
    t_np = statistics.median(
        [best_of(lambda: simulate_reference(doc, gains, substeps=DEFAULT_SUBSTEPS), 1) for _ in range(3)]
    )
    t_ivp = best_of(lambda: simulate_reference(doc, gains, integrator="solve_ivp"), 1)

    rows = [
        ("compiled rollout (summary only)", t_sum, ""),
        ("compiled rollout (+ trajectories)", t_roll, ""),
        ("exact gradient, d rmse / d 11 gains", t_grad, f"{t_grad / t_roll:.2f}x one rollout (target <= 4)"),
        ("exact Jacobian, 3 signals x 11 gains", t_jac, f"{t_jac / t_roll:.2f}x one rollout"),
        ("batch, 1 thread, per rollout", t_b1, ""),
        ("batch, 2 threads, per rollout", t_b2, f"throughput {t_b1 / t_b2:.2f}x single-core (target >= 1.6)"),
        ("NumPy per-sample loop (reference)", t_np, f"{t_np / t_roll:.0f}x slower than compiled (target >= 300)"),
        ("scipy solve_ivp, controller held", t_ivp, f"{t_ivp / t_roll:.0f}x slower than compiled (target >= 1000)"),
    ]
    print(f"paper-30m, experimental gains, {sc.n_samples + 1} samples, RK4 substeps {DEFAULT_SUBSTEPS}")
    print(f"{'what':<40} {'time':>12}  ratio")
    for name, t, note in rows:
        print(f"{name:<40} {t * 1e3:>9.3f} ms  {note}")


if __name__ == "__main__":
    main()
