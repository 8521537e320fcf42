"""Search strategies compared on paper-30m (ABSMC, mean rmse, hard constraints), one run.

For each method and seed: the best feasible objective vs the number of simulations. Methods:
ours (CMA-ES global + SLSQP on exact gradients), Optuna TPE alone (constrained), random search,
scipy differential_evolution (on the same feasibility-penalised objective, log gains).
Reports, per method, the median over seeds of the final best value and of the simulations
needed to come within 2 % of the best value any method found.

Ours runs with `--budget` simulations, the others with 3x that (so "needs 3x as many" is
observable). Run: `.venv/bin/python -m bench.tuning [--budget 2000] [--seeds 5]`.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import statistics
import time

import numpy as np
from scipy.optimize import differential_evolution

from tuner.jobspec import parse_job
from tuner.objective import Objective
from tuner.search import Search, Space
from tuner.tune import tuning_scenarios

Curve = list[tuple[int, float]]


def spec_for(method: str, budget: int, seed: int):  # type: ignore[no-untyped-def]
    strategy = {
        "ours": {"global": "cmaes", "local": "slsqp"},
        "tpe": {"global": "tpe", "local": "none"},
        "random": {"global": "random", "local": "none"},
        "de": {"global": "random", "local": "none"},
    }[method]
    return parse_job({"name": f"bench-{method}", "scenarios": ["paper-30m"], "seed": seed, "strategy": strategy,
                      "budget": {"max_simulations": budget, "max_wall_s": 3600}})


def run_optuna(method: str, budget: int, seed: int) -> Curve:
    spec = spec_for(method, budget, seed)
    obj = Objective(spec.controller, tuning_scenarios(spec))
    return Search(spec, obj).run().history


def run_de(budget: int, seed: int) -> Curve:
    spec = spec_for("de", budget, seed)
    obj = Objective(spec.controller, tuning_scenarios(spec))
    space = Space(spec.search_bounds(), {})
    dists = space.distributions()
    names = list(dists)
    bounds = [(math.log(d.low), math.log(d.high)) for d in dists.values()]
    best = math.inf
    curve: Curve = []

    class Done(Exception):
        pass

    def f(zs: np.ndarray) -> np.ndarray:  # vectorised: columns are candidates
        nonlocal best
        if obj.simulations >= budget:
            raise Done
        size = zs.shape[1]
        zs = zs[:, : max(1, budget - obj.simulations)]  # never past the budget
        cands = [space.decode({n: math.exp(v) for n, v in zip(names, z, strict=True)}) for z in zs.T]
        evals = obj.evaluate(cands)
        for e in evals:
            if e.feasible and e.objective is not None and e.objective < best:
                best = e.objective
                curve.append((obj.simulations, best))
        vals = np.array([e.penalised for e in evals])
        return np.pad(vals, (0, size - vals.size), constant_values=1e6)

    with contextlib.suppress(Done):
        differential_evolution(f, bounds, seed=seed, vectorized=True, updating="deferred", maxiter=10**6,
                               popsize=15, tol=0, polish=False)
    return curve


def sims_to(curve: Curve, target: float) -> float:
    for s, v in curve:
        if v <= target:
            return float(s)
    return math.inf


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=int, default=2000)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--others-budget", type=int, default=None,
                    help="budget of the other methods (default 3x --budget: enough to see whether "
                         "they need 3x our simulations)")
    args = ap.parse_args()
    others_budget = args.others_budget or 3 * args.budget
    methods = ["ours", "tpe", "random", "de"]
    curves: dict[str, list[Curve]] = {m: [] for m in methods}
    walls: dict[str, list[float]] = {m: [] for m in methods}
    for seed in range(args.seeds):
        for m in methods:
            t0 = time.perf_counter()
            budget = args.budget if m == "ours" else others_budget
            c = run_de(budget, seed) if m == "de" else run_optuna(m, budget, seed)
            walls[m].append(time.perf_counter() - t0)
            curves[m].append(c)
            print(f"seed {seed} {m:<7} best {c[-1][1] if c else math.nan:.6g} deg after {c[-1][0] if c else 0} sims"
                  f"  ({walls[m][-1]:.1f} s)", flush=True)
    best_any = min(v for cs in curves.values() for c in cs for _, v in c)
    target = 1.02 * best_any
    print(f"\nbest value any method found: {best_any:.6g} deg; target (within 2 %): {target:.6g} deg")
    print(f"{'method':<8} {'median best [deg]':>18} {'median sims to target':>22} {'reached':>8} {'median wall [s]':>16}")
    med_sims = {}
    for m in methods:
        finals = [c[-1][1] if c else math.inf for c in curves[m]]
        to = [sims_to(c, target) for c in curves[m]]
        med_sims[m] = statistics.median(to)
        reached = sum(math.isfinite(t) for t in to)
        print(f"{m:<8} {statistics.median(finals):>18.6g} {med_sims[m]:>22} {reached:>5}/{len(to)} {statistics.median(walls[m]):>16.1f}")
    others = sorted((v, m) for m, v in med_sims.items() if m != "ours")
    nxt_v, nxt = others[0]
    if math.isinf(med_sims["ours"]):
        print("\nours did not reach the target within the budget (median)")
    elif math.isinf(nxt_v):
        print(f"\nours: {med_sims['ours']:.0f} sims; no other method reached the target within {others_budget} "
              f"simulations (ratio > {others_budget / med_sims['ours']:.1f}x; target >= 3x)")
    else:
        print(f"\nours: {med_sims['ours']:.0f} sims vs next best ({nxt}) {nxt_v:.0f}: "
              f"{nxt_v / med_sims['ours']:.1f}x fewer (target >= 3x)")


if __name__ == "__main__":
    main()
