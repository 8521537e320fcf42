"""Search reliability: one job spec tuned with seeds 0..N-1, each within the spec's own budget.

For every seed: the tuned rmse (at the spec's substeps), the rmse re-simulated at 10 RK4
substeps (the comparison of issue 8: at 0.0006 deg the integration itself moves rmse by ~3 %),
`u_tv`, the simulations used and the wall time; then how many seeds end within 5 % of the best
of them (at 10 substeps).

Run: `.venv/bin/python -m bench.seeds [examples/paper-30m.yaml] [--seeds 10] [--json out.json]`.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from tuner.simulate import simulate
from tuner.tune import run_tuning
from tuner.tune_cli import load_spec_file

FINE_SUBSTEPS = 10
TOLERANCE = 0.05


def run_seed(path: str, seed: int, budget: int | None = None) -> dict[str, Any]:
    spec = load_spec_file(path)
    update: dict[str, Any] = {"seed": seed}
    if budget is not None:
        update["budget"] = spec.budget.model_copy(update={"max_simulations": budget})
    spec = spec.model_copy(update=update)
    t0 = time.monotonic()
    doc = run_tuning(spec)
    wall = time.monotonic() - t0
    sc = doc["provenance"]["scenarios"][0]
    fine = simulate(sc["document"], doc["gains"], spec.controller, substeps=FINE_SUBSTEPS).metrics
    m = doc["metrics"][sc["name"]]
    return {
        "seed": seed, "rmse_deg": m["rmse_deg"], "rmse_deg_fine": fine["rmse_deg"], "u_tv": m["u_tv"],
        "feasible": doc["objective"]["feasible"], "simulations": doc["search"]["simulations"],
        "budget": spec.budget.max_simulations, "wall_s": round(wall, 1), "gains": doc["gains"],
    }


def table(rows: list[dict[str, Any]]) -> tuple[list[str], int]:
    best = min(r["rmse_deg_fine"] for r in rows)
    lines = [f"| seed | rmse deg ({FINE_SUBSTEPS} substeps) | / best | tuned rmse deg | u_tv | sims / budget | wall s |",
             "|---|---|---|---|---|---|---|"]
    ok = 0
    for r in rows:
        rel = r["rmse_deg_fine"] / best
        ok += rel <= 1 + TOLERANCE
        lines.append(f"| {r['seed']} | {r['rmse_deg_fine']:.6f} | {rel:.3f} | {r['rmse_deg']:.6f} | {r['u_tv']:.3f} | "
                     f"{r['simulations']} / {r['budget']} | {r['wall_s']} |")
    lines.append(f"\n{ok} of {len(rows)} seeds within {100 * TOLERANCE:.0f} % of the best ({best:.6f} deg)")
    return lines, ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec", nargs="?", default="examples/paper-30m.yaml")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--budget", type=int, help="override max_simulations (default: the spec's)")
    ap.add_argument("--json", help="also write the rows here")
    args = ap.parse_args()
    rows = []
    for seed in range(args.first, args.first + args.seeds):
        rows.append(run_seed(args.spec, seed, args.budget))
        r = rows[-1]
        print(f"seed {seed}: rmse {r['rmse_deg_fine']:.6f} deg at {FINE_SUBSTEPS} substeps, u_tv {r['u_tv']:.3f}, "
              f"{r['simulations']} sims, {r['wall_s']} s", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    print("\n".join(table(rows)[0]))


if __name__ == "__main__":
    main()
