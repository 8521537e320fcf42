"""Campaigns against the tests' rigs (issue 17): round 0 from three runs logged with the paper's
experimental gains, round 1 with one more run logged with round 0's gains, each judged on the rig
itself (`tests.rigs.judge`: the tests' independent reference simulator with the effects the
product does not model, at converged substeps) against the gains tuned directly on it
(`tests/rigs/*.json`, `tests.rigs.rig_optimum`).

    python -m bench.campaign [--rig NAME ...] [--rounds 2] [--unseen | --all] [--work DIR] [--out FILE]
                             [--compile-log]

Default rigs: in-family and the outside ones; `--unseen` the unseen ones instead, `--all` both.
Prints, per rig and round: the structure chosen, the adequacy, the gains' rmse / max / u_tv on
the rig, the ratio to the rig's optimum, whether every hard constraint and u_tv <= 0.3 held, the
round's wall and CPU time and the machine's load; then the issue's acceptance 4 and 5 per row
(round 0: constraints held and ratio <= 3; round 1: <= 1.5; each round <= 300 s) and overall.
Writes the rows and the verdicts as JSON to `--out` (default `out/bench-campaign.json`).
Needs the tests' modules (run from the repository).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from tests.rigs import (
    IN_FAMILY,
    OUTSIDE,
    RIGS,
    U_TV_MAX,
    UNSEEN,
    judge,
    log_run,
    paper_gains,
    rig_optimum,
)
from tuner.campaign import run_round

REFS = [({"target_deg": 95, "move_time_s": 6}, 1), ({"target_deg": 70, "move_time_s": 4}, 2),
        ({"target_deg": 85, "move_time_s": 5}, 3)]
RATIO_MAX = {0: 3.0, 1: 1.5}  # issue 17, acceptance 4: round 0 within 3x the rig's optimum, round 1 1.5x
WALL_MAX_S = 300.0  # acceptance 5: a round, calibration and tuning together, in 5 minutes


def campaign_rows(rig: str, work: Path, rounds: int, known: dict[str, int] | None = None) -> list[dict[str, Any]]:
    """Rounds of one rig's campaign; `known` goes into campaign.yaml (what its datasheet would say:
    not the acceptance setting, where the campaign knows nothing of the rig)."""
    d = work / rig
    if d.exists():
        import shutil

        shutil.rmtree(d)
    (d / "runs").mkdir(parents=True)
    (d / "campaign.yaml").write_text("base: rig-30m\n" + (f"known: {json.dumps(known)}\n" if known else ""))
    for i, (ref, seed) in enumerate(REFS):
        (d / "runs" / f"run-{i}.csv").write_text(log_run(rig, paper_gains(), reference=ref, seed=seed))
    best = rig_optimum(rig)["metrics"]["rmse_deg"]
    rows = []
    for k in range(rounds):
        load0 = os.getloadavg()[0]
        t0, c0 = time.monotonic(), time.process_time()
        res = run_round(d, lambda m, r=rig, t=t0: print(f"  {time.monotonic() - t:6.1f} s {r}: {m}", file=sys.stderr,
                                                        flush=True))
        wall, cpu = time.monotonic() - t0, time.process_time() - c0
        load1 = os.getloadavg()[0]
        camp = (res.gainset or {}).get("campaign", {})
        on_rig = judge(rig, res.gainset["gains"]) if res.gainset and res.safe else None
        ratio = on_rig["rmse_deg"] / best if on_rig and on_rig["rmse_deg"] is not None else None
        ok = bool(on_rig and on_rig["ok"])
        rows.append({
            "rig": rig, "kind": RIGS[rig].kind, "round": k, "structure": camp.get("structure", {}).get("chosen"),
            "adequacy": camp.get("adequacy", {}).get("verdict"), "margin_deg": camp.get("margin_deg"),
            "safe_predicted": res.safe, "reason": res.reason, "kept_from_round": camp.get("kept_from_round"),
            "rmse_deg": on_rig and on_rig["rmse_deg"], "max_deg": on_rig and on_rig["max_deg"],
            "final_err_deg": on_rig and on_rig["final_err_deg"], "u_tv": on_rig and on_rig["u_tv"],
            "constraints_on_rig": on_rig and on_rig["constraints"], "ok_on_rig": ok,
            "ratio": ratio, "optimum_rmse_deg": best,
            "predicted_rmse_deg": camp.get("predicted", {}).get("rmse_deg"),
            "wall_s": round(wall, 1), "cpu_s": round(cpu, 1), "load_1min": [round(load0, 2), round(load1, 2)],
            "gains": res.gainset["gains"] if res.gainset and res.safe else None,
        })
        r = rows[-1]
        r["accept_4"] = bool(ok and ratio is not None and ratio <= RATIO_MAX.get(k, RATIO_MAX[1]))
        r["accept_5"] = wall <= WALL_MAX_S
        print(f"  {rig} round {k}: {_line(r)}", file=sys.stderr, flush=True)
        if k + 1 < rounds and not (res.safe and res.gainset):
            print(f"  {rig}: round {k} deployed no gains: nothing to log, no round {k + 1}", file=sys.stderr, flush=True)
            for j in range(k + 1, rounds):  # counted as failed: the campaign has no gains to go on with
                rows.append({**{key: None for key in rows[-1]}, "rig": rig, "kind": RIGS[rig].kind, "round": j,
                             "reason": f"not run: round {k} deployed no gains", "ok_on_rig": False,
                             "optimum_rmse_deg": best, "wall_s": 0.0, "cpu_s": 0.0, "load_1min": [None, None],
                             "accept_4": False, "accept_5": True})
            break
        if k + 1 < rounds and res.gainset:  # log one run with this round's gains
            (d / "runs" / f"run-{3 + k}.csv").write_text(log_run(rig, res.gainset["gains"], seed=10 + k))
    return rows


HEADER = ("| rig | kind | round | structure | adequacy | rmse on rig [deg] | max [deg] | u_tv | constraints on rig "
          "| x optimum (optimum) | 4: ratio target | wall [s] (cpu) | load | 5: <= 300 s |")


def _line(r: dict[str, Any]) -> str:
    if r["structure"] is None and r["reason"] and r["reason"].startswith("not run"):
        return (f"| {r['rig']} | {r['kind']} | {r['round']} | - | - | - | - | - | {r['reason']} | - | "
                f"<= {RATIO_MAX.get(r['round'], RATIO_MAX[1]):g}: FAIL | - | - | - |")
    held = "held" if r["ok_on_rig"] else ("BROKEN" if r["rmse_deg"] is not None else "no gains")
    if r["rmse_deg"] is not None and not r["ok_on_rig"]:
        held += " (" + ", ".join(k for k, v in (r["constraints_on_rig"] or {}).items() if not v) + ")"
    target = RATIO_MAX.get(r["round"], RATIO_MAX[1])
    kept = r.get("kept_from_round")
    structure = r["structure"] if kept is None else f"{r['structure']} (kept round {kept}'s gains)"
    return (f"| {r['rig']} | {r['kind']} | {r['round']} | {structure} | {r['adequacy']} | {_f(r['rmse_deg'])} | "
            f"{_f(r['max_deg'])} | {_f(r['u_tv'])} | {held} | {_f(r['ratio'], 3)} ({_f(r['optimum_rmse_deg'])}) | "
            f"<= {target:g}: {'pass' if r['accept_4'] else 'FAIL'} | {r['wall_s']} ({r['cpu_s']}) | "
            f"{r['load_1min'][0]}-{r['load_1min'][1]} | {'pass' if r['accept_5'] else 'FAIL'} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--rig", action="append", help="a rig of tests/rigs.py (default: in-family and the outside ones)")
    ap.add_argument("--rounds", type=int, default=2)
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--unseen", action="store_true", help="the unseen rigs instead")
    group.add_argument("--all", action="store_true", help="in-family, the outside and the unseen rigs")
    ap.add_argument("--work", default="out/bench-campaign", help="folder of the campaigns (one per rig, replaced)")
    ap.add_argument("--out", default="out/bench-campaign.json", help="the JSON summary")
    ap.add_argument("--known", action="append", default=[], metavar="PATH=N",
                    help="campaign.yaml's `known` (e.g. sensors.encoder_latency_samples=1): the rig's datasheet "
                         "values, for a trial; the acceptance rows state nothing")
    ap.add_argument("--compile-log", action="store_true",
                    help="log every C compilation (the library, its size, seconds) to stderr: where a cold cache's time goes")
    args = ap.parse_args(argv)
    if args.compile_log:
        logging.basicConfig(format="  %(relativeCreated)9.0f ms [%(threadName)s] %(message)s")
        logging.getLogger("tuner.compile").setLevel(logging.INFO)
    known = {k: int(v) for k, _, v in (x.partition("=") for x in args.known)}
    rigs = args.rig or (UNSEEN if args.unseen else IN_FAMILY + OUTSIDE + UNSEEN if args.all else IN_FAMILY + OUTSIDE)
    started = datetime.now(UTC).isoformat(timespec="seconds")
    rows: list[dict[str, Any]] = []
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    for rig in rigs:
        rows += campaign_rows(rig, Path(args.work), args.rounds, known)
        out.write_text(json.dumps({"partial": True, "started": started, "rows": rows}, indent=2) + "\n")
    print(HEADER)
    print("|" + "---|" * HEADER.count(" | ") + "---|")
    for r in rows:
        print(_line(r))
    verdict = {
        "accept_4": {"met": all(r["accept_4"] for r in rows),
                     "failed": [f"{r['rig']} round {r['round']}" for r in rows if not r["accept_4"]],
                     "broke_a_constraint_on_the_rig": [f"{r['rig']} round {r['round']}" for r in rows
                                                       if r["rmse_deg"] is not None and not r["ok_on_rig"]]},
        "accept_5": {"met": all(r["accept_5"] for r in rows), "worst_wall_s": max((r["wall_s"] for r in rows), default=None),
                     "failed": [f"{r['rig']} round {r['round']} ({r['wall_s']} s)" for r in rows if not r["accept_5"]]},
    }
    print()
    for k in ("accept_4", "accept_5"):
        v = verdict[k]
        print(f"acceptance {k[-1]}: {'met' if v['met'] else 'NOT met'}" + ("" if v["met"] else f": {', '.join(v['failed'])}"))
    if verdict["accept_4"]["broke_a_constraint_on_the_rig"]:
        print("constraint broken on the rig: " + ", ".join(verdict["accept_4"]["broke_a_constraint_on_the_rig"]))
    summary = {"command": "python -m bench.campaign " + " ".join(argv if argv is not None else sys.argv[1:]),
               "started": started, "finished": datetime.now(UTC).isoformat(timespec="seconds"),
               "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "load_1min_end": os.getloadavg()[0]},
               "targets": {"ratio_max": RATIO_MAX, "u_tv_max": U_TV_MAX, "wall_max_s": WALL_MAX_S},
               "rows": rows, "verdict": verdict}
    out.write_text(json.dumps(summary, indent=2) + "\n")
    print(f"summary: {out}")
    return 0


def _f(v: Any, digits: int = 4) -> str:
    return "-" if v is None else f"{v:.{digits}g}" if isinstance(v, float) else str(v)


if __name__ == "__main__":
    raise SystemExit(main())
