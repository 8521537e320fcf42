"""Calibration benchmark: the example job (examples/calibrate.yaml: two 8 s runs, ten continuous
parameters plus the delay over 0..3) fitted with the exact replay Jacobian against the same fit
with scipy's finite-difference Jacobian (`jac="2-point"`, its default), in one run.

    python -m bench.calibration

Prints per method: wall time, replays and Jacobians (per run), replay-equivalents (a Jacobian
costs `ratio` replays, measured here side by side), the final cost, the held-out angle RMSE and
the errors against the truth (examples/recordings/truth.json), and how many of the truth values
lie inside the reported 95 % intervals.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from models.scenario import load_scenario
from tuner.calibrate import (
    build_result,
    fit,
    get_path,
    parse_spec,
    prepare_problem,
    read_spec_file,
)
from tuner.replay import ReplayTask, evaluate, replayer

ROOT = Path(__file__).resolve().parents[1]


def cost_ratio(prob: Any, rounds: int = 7) -> tuple[float, float, float]:
    """(replay s, Jacobian s, ratio): one run, medians of paired timings."""
    run = prob.runs[0]
    p = prob.p_of(prob.theta_ref)
    plain = ReplayTask(prob.key, p, None, run.command_m3_per_s, 2)
    sens = ReplayTask(prob.key, p, prob.B, run.command_m3_per_s, 2)
    evaluate(plain), evaluate(sens)
    tr, tj = [], []
    for _ in range(rounds):
        t0 = time.perf_counter()
        evaluate(plain)
        t1 = time.perf_counter()
        evaluate(sens)
        t2 = time.perf_counter()
        tr.append(t1 - t0)
        tj.append(t2 - t1)
    r, j = float(np.median(tr)), float(np.median(tj))
    return r, j, j / r


def main() -> None:
    doc, texts, folder = read_spec_file(ROOT / "examples" / "calibrate.yaml")
    prob = prepare_problem(parse_spec(doc), texts, folder)
    t0 = time.perf_counter()
    replayer(prob.key)  # compiled (or loaded from the disk cache) before any timing
    compile_s = time.perf_counter() - t0
    truth = load_scenario(json.loads((ROOT / "examples/recordings/truth.json").read_text())).model_dump(mode="json")
    t_rep, t_jac, ratio = cost_ratio(prob)
    n = len(prob.params)
    print(f"example: {len(prob.runs)} fitted runs x {len(prob.runs[0].t_s)} samples, {n} continuous parameters "
          f"+ delay over {list(prob.delays)}, {prob.spec.starts} starts; compile/load {compile_s:.1f} s")
    print(f"one replay {1e3 * t_rep:.1f} ms, one exact Jacobian ({n} directions) {1e3 * t_jac:.1f} ms: "
          f"a Jacobian = {ratio:.2f} replays (finite differences: {n} replays)")
    rows = []
    for label, jac in (("exact Jacobian", "exact"), ("finite differences", "2-point")):
        t0 = time.perf_counter()
        fr = fit(prob, jac=jac)
        wall = time.perf_counter() - t0
        result = build_result(prob, fr, wall)
        eq = fr.counter.replays + ratio * fr.counter.jacobians
        errs = {k: abs(v["estimate"] / get_path(truth, k) - 1) for k, v in result["parameters"].items()
                if k != "control_delay_samples" and get_path(truth, k) != 0}
        inside = sum(v["ci95"][0] <= get_path(truth, k) <= v["ci95"][1] for k, v in result["parameters"].items()
                     if k != "control_delay_samples")
        (hold,) = result["holdout"].values()
        rows.append((label, wall, fr.counter.replays, fr.counter.jacobians, eq, fr.cost, fr.delay,
                     hold["angle_rmse_deg"], errs, inside))
    print()
    print("| method | wall s | replays | Jacobians | replay-equivalents | cost | delay | holdout angle RMSE deg | worst rel. error | truth in 95 % CI |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for label, wall, nr, nj, eq, cost, d, hold, errs, inside in rows:
        print(f"| {label} | {wall:.2f} | {nr} | {nj} | {eq:.0f} | {cost:.1f} | {d} | {hold:.5f} | "
              f"{max(errs.values()):.2%} | {inside}/{n} |")
    print()
    print("relative errors (exact Jacobian fit): " + ", ".join(f"{k} {v:.3%}" for k, v in rows[0][8].items()))
    e, f = rows[0], rows[1]
    print(f"finite differences / exact: wall {f[1] / e[1]:.2f}x, replay-equivalents {f[4] / e[4]:.2f}x")


if __name__ == "__main__":
    main()
