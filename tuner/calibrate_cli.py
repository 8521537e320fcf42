"""`tuner replay`, `tuner calibrate` and `tuner record`: recorded rig runs on the command line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, int):
        return str(v)
    return f"{v:.6g}"


def cmd_replay(args: argparse.Namespace) -> int:
    from tuner.calibrate import load_any_scenario, replay_recording
    from tuner.recordings import read_recording

    sc = load_any_scenario(args.scenario, "--scenario")
    run = read_recording(args.run, sc.sample_time_s)
    rep = replay_recording(sc, run, substeps=args.substeps)
    if args.plot:
        from tuner.calibrate import fit_png

        Path(args.plot).write_bytes(fit_png([(Path(args.run).name, run, rep.Y)], f"replay of {Path(args.run).name} on {sc.name}"))
    if args.json:
        print(json.dumps({"scenario": sc.name, "run": args.run, **rep.metrics}))
        return 0
    m = rep.metrics
    print(f"replay of {args.run} on scenario {sc.name} ({m['samples']} samples, delay {sc.control_delay_samples}, "
          f"RK4 substeps {m['substeps']})")
    print(f"  angle RMSE          {_fmt(m['angle_rmse_deg'])} deg   (max |error| {_fmt(m['angle_max_abs_deg'])} deg)")
    if m["load_pressure_rmse_mpa"] is not None:
        print(f"  load pressure RMSE  {_fmt(m['load_pressure_rmse_mpa'])} MPa   (max |error| {_fmt(m['load_pressure_max_abs_mpa'])} MPa)")
    else:
        print("  load pressure       not recorded")
    if args.plot:
        print(f"plot written to {args.plot}")
    return 0


class Progress:
    """Calibration progress on stderr: one line every 2 s (rewritten in place on a terminal)."""

    def __init__(self, stream: Any = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.monotonic()
        self.last = 0.0

    def __call__(self, evaluations: int, best: float | None, **extra: Any) -> None:
        now = time.monotonic()
        if now - self.last < (0.5 if self.tty else 2.0) and extra.get("phase") != "done":
            return
        self.last = now
        text = (f"calibrate: {now - self.t0:5.1f} s  {evaluations} replays+jacobians  "
                f"best weighted rms {_fmt(best)}  {extra.get('phase', '')}")
        if self.tty:
            print("\r" + text.ljust(100), end="", file=self.stream, flush=True)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty:
            print(file=self.stream)


def summary_lines(doc: dict[str, Any]) -> list[str]:
    """The table printed at the end: parameter, initial, estimate, 95 % interval; the fit."""
    rows = [("parameter", "initial", "estimate", "95 % interval")]
    for name, p in doc["parameters"].items():
        lo, hi = p["ci95"]
        rows.append((name, _fmt(p["initial"]), _fmt(p["estimate"]), f"[{_fmt(lo)}, {_fmt(hi)}]"))
    w = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(r)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    for label, part in (("fit", doc["fit"]), ("holdout", doc["holdout"])):
        for run, m in part.items():
            pr = "" if m["load_pressure_rmse_mpa"] is None else f"  pressure RMSE {_fmt(m['load_pressure_rmse_mpa'])} MPa"
            lines.append(f"{label:<8} {run}: angle RMSE {_fmt(m['angle_rmse_deg'])} deg{pr}")
    s = doc["search"]
    lines.append(f"search: {s['replays']} replays, {s['jacobians']} Jacobians (per run), delays {s['delays']}, "
                 f"{s['starts']} starts, {s['fit_wall_s']:.1f} s")
    lines += [f"warning: {w}" for w in doc["warnings"]]
    return lines


def cmd_calibrate(args: argparse.Namespace) -> int:
    from tuner.calibrate import fit_png_of_result, read_spec_file, run_calibration
    from tuner.tune_cli import write_json_atomic

    doc, texts, folder = read_spec_file(args.spec)
    rep = Progress()
    try:
        result = run_calibration(doc, texts, progress=rep, base_dir=folder)
    finally:
        rep.close()
    write_json_atomic(Path(args.output), result)
    if args.plot:
        Path(args.plot).write_bytes(fit_png_of_result(result, texts))
    print("\n".join(summary_lines(result)))
    print(f"calibration written to {args.output}" + (f", plot to {args.plot}" if args.plot else ""))
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from tuner.calibrate import load_any_scenario
    from tuner.gains import DEFAULT_GAINS, read_gains_option
    from tuner.recordings import record_run

    sc = load_any_scenario(args.scenario, "--scenario")
    gains = read_gains_option(args.gains) if args.gains else DEFAULT_GAINS[args.controller]
    text = record_run(sc, gains, args.controller)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"{text.count(chr(10)) - 1} samples of {sc.name} / {args.controller} written to {out}")
    return 0


def register(sub: Any) -> None:

    p = sub.add_parser("replay", help="replay a recorded run open loop on a scenario; fit RMSE per signal")
    p.add_argument("--scenario", default="paper-30m", help="preset, scenario file or calibration result (default paper-30m)")
    p.add_argument("--run", required=True, metavar="FILE.csv", help="recorded run (t_s, command_m3_per_s, angle_deg[, load_pressure_mpa])")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="OUT.png", help="measured vs replayed angle and pressure, with the residuals")
    p.add_argument("--substeps", type=int, default=None,
                   help="RK4 steps per sample (default: doubled from 2 until the replay moves by at most a "
                        "quarter of the encoder step; the output names the substeps used)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("calibrate", help="fit scenario parameters to recorded runs; write calibration/v1")
    p.add_argument("spec", help="calibration job (JSON/YAML)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.json", help="where to write the calibration/v1 result")
    p.add_argument("--plot", metavar="FIT.png", help="every run: measured vs calibrated replay, residuals")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("record", help="simulate a closed-loop run and log it as a rig would (CSV)")
    p.add_argument("--scenario", default="paper-30m", help="preset or scenario file (the truth)")
    p.add_argument("--controller", default="absmc", choices=["absmc", "smc_dob", "smc", "pi"],
                   help="controller law of the simulated run (default absmc)")
    p.add_argument("--gains", help="FILE or k1=..,k2=.. (default: the paper's experimental gains, or the "
                   "documented baseline defaults)")
    p.add_argument("-o", "--output", required=True, metavar="RUN.csv",
                   help="where to write the run (t_s, command_m3_per_s, angle_deg, load_pressure_mpa)")
    p.set_defaults(func=cmd_record)


