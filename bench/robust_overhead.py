"""How much of a robust `tuner tune` command is the search (issue 8, acceptance 6).

The job: `paper-30m` and `paper-50m` plus 18 seeded variations (20 scenarios), `worst`
aggregation, `u_tv <= 0.3`, a 0.02 deg margin, the default budget (4000 simulations). The
command `tuner tune JOB -o OUT` is run as a fresh process, timed from the outside; the search's
own `wall_s` (`search.wall_s` in the gain set: from the moment the scenarios are prepared to the
end of the search) is read from its output. Target: search wall_s >= 75 % of the command's wall.

The first round warms the on-disk compile cache (a machine tunes a structure many times and
compiles it once); the ratio is the median of the rounds after it. `--timeline` also prints, for
one extra in-process run, where the rest of the command's time goes (imports, preparation, the
integration check, exit).

Run: `.venv/bin/python -m bench.robust_overhead [--rounds 3] [--timeline]`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

TARGET = 0.75
JOB: dict[str, Any] = {
    "name": "robust20",
    "controller": "absmc",
    "scenarios": ["paper-30m", "paper-50m"],
    "variations": {"base": "paper-30m", "draws": 18, "seed": 2024},
    "aggregation": {"kind": "worst"},
    "constraints": {"u_tv_max": 0.3, "angle_margin_deg": 0.02},
    "seed": 0,
}


def tuner_command() -> list[str]:
    exe = Path(sys.executable).with_name("tuner")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "import sys, tuner.cli; sys.exit(tuner.cli.main())"]


def run_once(spec: Path, out: Path) -> tuple[float, float, float, int]:
    """(command wall [s], provenance wall_s, search wall_s, simulations) of one fresh process."""
    t0 = time.perf_counter()
    proc = subprocess.run([*tuner_command(), "tune", str(spec), "-o", str(out)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1):
        raise SystemExit(f"tuner tune failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-1:]}")
    doc = json.loads(out.read_text())
    return wall, doc["provenance"]["wall_s"], doc["search"]["wall_s"], doc["search"]["simulations"]


TIMELINE = r'''
import os, sys, time
T0 = time.monotonic()
real_stdout, sys.stdout = sys.stdout, open(os.devnull, "w")  # the command's own summary
marks = []
def mark(s): marks.append((time.monotonic() - T0, s))
import tuner.cli
mark("import tuner.cli")
import tuner.tune as tt, tuner.search as ts, tuner.objective as to
mark("import tuner.tune (search, objective, ...)")
for name in ("integration_check", "build_gainset"):
    f = getattr(tt, name)
    def g(*a, _f=f, _n=name, **k):
        mark("start " + _n); r = _f(*a, **k); mark(_n); return r
    setattr(tt, name, g)
run, init = ts.Search.run, to.Objective.__init__
def run_(self):
    mark("prepare the scenarios (Objective)"); r = run(self); mark("search"); return r
ts.Search.run = run_
def init_(self, *a, **k):
    mark("load spec, draw scenarios"); init(self, *a, **k)
to.Objective.__init__ = init_
try:
    tuner.cli.main(sys.argv[1:])
except SystemExit:
    pass
mark("write, summary")
last = 0.0
for t, s in marks:
    if not s.startswith("start "):
        print(f"{t - last:8.3f} s  {s}", file=real_stdout)
    last = t
print(f"{time.monotonic() - T0:8.3f} s  in-process total (+ interpreter start and exit outside)", file=real_stdout)
'''


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3, help="measured runs after the warm-up run")
    ap.add_argument("--timeline", action="store_true", help="also break one in-process run down by phase")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        spec, out = Path(tmp, "robust20.yaml"), Path(tmp, "out.json")
        spec.write_text(yaml.safe_dump(JOB, sort_keys=False))
        run_once(spec, out)  # warm the compile cache
        rows = [run_once(spec, out) for _ in range(args.rounds)]
        print("20-scenario robust job (paper-30m, paper-50m, 18 variations), default budget, warm compile cache")
        print(f"{'command wall':>13} {'run_tuning':>11} {'search':>8} {'sims':>6} {'search/command':>15}")
        for wall, prov, search, sims in rows:
            print(f"{wall:>11.2f} s {prov:>9.2f} s {search:>6.2f} s {sims:>6} {search / wall:>15.1%}")
        ratio = statistics.median(r[2] / r[0] for r in rows)
        print(f"median search / command: {ratio:.1%} (target >= {TARGET:.0%})  {'ok' if ratio >= TARGET else 'FAILED'}")
        if args.timeline:
            print("\none run in process, by phase:")
            subprocess.run([sys.executable, "-c", TIMELINE, "tune", str(spec), "-o", str(out)],
                           stderr=subprocess.DEVNULL, check=False)
    return 0 if ratio >= TARGET else 1


if __name__ == "__main__":
    sys.exit(main())
