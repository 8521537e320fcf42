"""Campaigns against the tests' rigs (issue 17): round 0 from three runs logged with the paper's
experimental gains, round 1 with one more run logged with round 0's gains, each judged on the rig
itself against the gains tuned directly on it (tests/rigs/*.json).

    python -m bench.campaign [--rig NAME ...] [--rounds 2] [--unseen] [--out DIR]

Prints, per rig and round: the structure chosen, the adequacy, the gains' rmse / max / u_tv on
the rig, the ratio to the rig's optimum, whether every hard constraint and u_tv <= 0.3 held, the
predicted rmse, and the round's wall time. Needs the tests' modules (run from the repository).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from tests.rigs import IN_FAMILY, OUTSIDE, UNSEEN, judge, log_run, paper_gains, rig_optimum
from tuner.campaign import run_round

REFS = [({"target_deg": 95, "move_time_s": 6}, 1), ({"target_deg": 70, "move_time_s": 4}, 2),
        ({"target_deg": 85, "move_time_s": 5}, 3)]


def campaign_rows(rig: str, out: Path, rounds: int) -> list[dict[str, Any]]:
    d = out / rig
    (d / "runs").mkdir(parents=True, exist_ok=True)
    (d / "campaign.yaml").write_text("base: rig-30m\n")
    for i, (ref, seed) in enumerate(REFS):
        (d / "runs" / f"run-{i}.csv").write_text(log_run(rig, paper_gains(), reference=ref, seed=seed))
    best = rig_optimum(rig)["metrics"]["rmse_deg"]
    rows = []
    for k in range(rounds):
        t0 = time.monotonic()
        res = run_round(d, lambda m, r=rig: print(f"  {r}: {m}", file=sys.stderr, flush=True))
        wall = time.monotonic() - t0
        camp = (res.gainset or {}).get("campaign", {})
        on_rig = judge(rig, res.gainset["gains"]) if res.gainset else None
        rows.append({"rig": rig, "round": k, "structure": camp.get("structure", {}).get("chosen"),
                     "adequacy": camp.get("adequacy", {}).get("verdict"), "safe_predicted": res.safe,
                     "rmse_deg": on_rig and on_rig["rmse_deg"], "max_deg": on_rig and on_rig["max_deg"],
                     "u_tv": on_rig and on_rig["u_tv"], "ok_on_rig": on_rig and on_rig["ok"],
                     "ratio": on_rig and on_rig["rmse_deg"] / best, "optimum_rmse_deg": best,
                     "predicted_rmse_deg": camp.get("predicted", {}).get("rmse_deg"), "wall_s": round(wall, 1)})
        if k + 1 < rounds and res.safe and res.gainset:  # log one run with this round's gains
            (d / "runs" / f"run-{3 + k}.csv").write_text(log_run(rig, res.gainset["gains"], seed=10 + k))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", action="append", help="a rig of tests/rigs.py (default: in-family and the outside ones)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--unseen", action="store_true", help="the unseen rigs instead")
    ap.add_argument("--out", default="out/bench-campaign")
    args = ap.parse_args(argv)
    rigs = args.rig or (UNSEEN if args.unseen else IN_FAMILY + OUTSIDE)
    rows = []
    for rig in rigs:
        rows += campaign_rows(rig, Path(args.out), args.rounds)
    print("| rig | round | structure | adequacy | rmse on rig [deg] | max [deg] | u_tv | constraints | x optimum | predicted rmse | wall [s] |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['rig']} | {r['round']} | {r['structure']} | {r['adequacy']} | {_f(r['rmse_deg'])} | {_f(r['max_deg'])} | "
              f"{_f(r['u_tv'])} | {'held' if r['ok_on_rig'] else 'BROKEN' if r['ok_on_rig'] is not None else 'no gains'} | "
              f"{_f(r['ratio'])} | {_f(r['predicted_rmse_deg'])} | {r['wall_s']} |")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "rows.json").write_text(json.dumps(rows, indent=2) + "\n")
    return 0


def _f(v: Any) -> str:
    return "-" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)


if __name__ == "__main__":
    raise SystemExit(main())
