"""Check a gain set tuned by `examples/rig.yaml` against issue 8's acceptance 3, independently of
the tuning run: its rmse on `rig-30m`, and every hard constraint (max angle <= 95.2 deg, final
angle in the window, no divergence) on the job's validation draws and on variations the job never
saw: paper-50m loads with a 2-sample delay, 1.5x rig-30m's friction and a 3 % dead band, under
fresh draws of the truth factors, the spool time constant and the sensors.

Run: `.venv/bin/python -m bench.rig_check out/rig.json [--draws 30]`; exit code 1 if a claim fails.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml

import tuner
from models.scenario import Scenario, preset
from tuner.jobspec import Constraints, MonteCarlo, parse_job
from tuner.objective import scenario_violations
from tuner.tune import validation_scenarios
from tuner.variations import draw_scenarios

RMSE_TARGET_DEG = 0.005


def harsh_base() -> dict[str, Any]:
    """paper-50m loads, rig-30m friction x 1.5, a 3 % dead band and a 2-sample delay."""
    doc = preset("rig-30m").document()
    doc["name"] = "rig-50m-harsh"
    doc["load"] = preset("paper-50m").document()["load"]
    doc["friction"] = dict(doc["friction"], coulomb_n=600.0, static_n=900.0)
    doc["valve"]["deadband_fraction"] = 0.03
    doc["control_delay_samples"] = 2
    return doc


def unseen(draws: int) -> list[Scenario]:
    mc = MonteCarlo.model_validate({"base": harsh_base(), "draws": draws, "seed": 424242, "load_scale": {"low": 1.0, "high": 1.0}})
    return [Scenario.model_validate(harsh_base()), *draw_scenarios(mc, "unseen")]


def check(gains: dict[str, float], scenarios: list[Scenario]) -> tuple[bool, float, list[str]]:
    """(every hard constraint met, worst rmse_deg, names of the failing scenarios)."""
    worst, failed = 0.0, []
    for sc in scenarios:
        m = tuner.simulate(sc, gains).metrics
        if m["rmse_deg"] is not None:
            worst = max(worst, m["rmse_deg"])
        if any(v > 0 for v in scenario_violations(sc, m, Constraints()).values()):
            failed.append(f"{sc.name} (max {m['max_deg']}, final err {m['final_err_deg']})")
    return not failed, worst, failed


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("gainset", type=Path)
    ap.add_argument("--spec", type=Path, default=Path("examples/rig.yaml"))
    ap.add_argument("--draws", type=int, default=30, help="unseen harsh variations")
    args = ap.parse_args()
    gains = json.loads(args.gainset.read_text())["gains"]
    spec = parse_job(yaml.safe_load(args.spec.read_text()))
    rig = tuner.simulate("rig-30m", gains).metrics
    ok_rig = rig["rmse_deg"] is not None and rig["rmse_deg"] <= RMSE_TARGET_DEG
    print(f"rig-30m: rmse {rig['rmse_deg']:.6f} deg (target <= {RMSE_TARGET_DEG}), max {rig['max_deg']:.4f} deg, "
          f"u_tv {rig['u_tv']:.4f}  {'ok' if ok_rig else 'FAILED'}")
    results = []
    for label, scenarios in (("validation (the job's)", validation_scenarios(spec)), ("unseen harsh", unseen(args.draws))):
        ok, worst, failed = check(gains, scenarios)
        results.append(ok)
        print(f"{label}: {len(scenarios)} scenarios, hard constraints met on {len(scenarios) - len(failed)}, "
              f"worst rmse {worst:.6f} deg  {'ok' if ok else 'FAILED: ' + ', '.join(failed)}")
    return 0 if ok_rig and all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
