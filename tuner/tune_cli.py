"""`tuner tune`, `tuner batch` and `tuner compare`: batch tuning from the command line."""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

from models.controllers import CONTROLLERS
from models.errors import InvalidInput
from models.scenario import read_document


def load_spec_file(path: str | Path) -> Any:
    from tuner.jobspec import parse_job

    p = Path(path)
    if not p.exists():
        raise InvalidInput(str(p), "spec file not found")
    return parse_job(read_document(p))


def write_json_atomic(path: Path, doc: Any) -> None:
    """Write then rename: an interrupted run never leaves a half-written result behind."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    os.replace(tmp, path)


class Reporter:
    """Progress of one or more tuning jobs on stderr: rich progress bars on a terminal, plain
    lines (each job at most every 5 s) otherwise. `reporter.for_job(name)` is a progress callback."""

    def __init__(self, totals: dict[str, int], stream: Any = None) -> None:
        self.stream = stream or sys.stderr
        self.totals = totals
        self.tty = self.stream.isatty()
        self.last: dict[str, float] = {}
        self._progress: Any = None
        self._tasks: dict[str, Any] = {}
        if self.tty:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._progress = Progress(
                TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} sims"),
                TextColumn("{task.fields[best]}"), TimeElapsedColumn(), console=Console(file=self.stream),
            )
            self._progress.start()
            self._tasks = {n: self._progress.add_task(n, total=t, best="") for n, t in totals.items()}

    def update(self, name: str, simulations: int, best: float | None, phase: str = "") -> None:
        text = "best rmse " + (f"{best:.5g} deg" if best is not None else "(none feasible yet)")
        if self._progress is not None:
            self._progress.update(self._tasks[name], completed=min(simulations, self.totals[name]), best=f"{phase} {text}")
        elif time.monotonic() - self.last.get(name, 0.0) >= 5:
            self.last[name] = time.monotonic()
            print(f"{name}: {simulations}/{self.totals[name]} simulations, {phase}, {text}", file=self.stream, flush=True)

    def for_job(self, name: str) -> Any:
        return lambda simulations, best, **extra: self.update(name, simulations, best, extra.get("phase", ""))

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()


def summary_lines(doc: dict[str, Any]) -> list[str]:
    obj = doc["objective"]
    lines = [
        f"controller {doc['controller']}   objective ({obj['aggregation']['kind']} rmse) "
        f"{obj['value_rmse_deg']:.5g} deg   feasible {str(obj['feasible']).lower()}",
        "gains      " + " ".join(f"{k}={v:.6g}" for k, v in doc["gains"].items()),
        f"certificate {'admissible' if doc['certificate']['admissible'] else 'NOT admissible'}"
        f" (q_min_eig {doc['certificate']['q_min_eig']})",
    ]
    for name, m in doc["metrics"].items():
        if m.get("diverged"):
            lines.append(f"  {name:<14} diverged")
            continue
        lines.append(
            f"  {name:<14} rmse {m['rmse_deg']:.5g} deg  max {m['max_deg']:.4f} deg  final err {m['final_err_deg']:+.4f}"
            f"  u_tv {m['u_tv']:.4g}  sat {m['sat_frac']:.3f}"
        )
    if doc.get("validation"):
        v = doc["validation"]
        lines.append(
            f"validation: {v['n']} scenarios, hard constraints met on {100 * v['hard_constraints_met_fraction']:.1f} %,"
            f" rmse mean {v['rmse_deg_mean']:.5g} worst {v['rmse_deg_worst']:.5g} deg"
        )
    integ = doc.get("integration")
    if integ:
        flag = "" if integ["within_0_5_pct"] else "  (WARNING: above 0.5 %: consider `substeps`)"
        lines.append(f"integration: rmse moves by {100 * integ['worst_relative_difference']:.2f} % at "
                     f"{integ['fine_substeps']} RK4 substeps{flag}")
    s = doc["search"]
    lines.append(f"search: {s['simulations']} simulations ({s['rejected_by_certificate']} candidates rejected by the certificate), {s['wall_s']:.1f} s")
    return lines


def plot_gainset(doc: dict[str, Any], path: str | Path) -> None:
    from tuner.plots import plot_runs
    from tuner.simulate import simulate

    runs = []
    for sc in doc["provenance"]["scenarios"][:4]:
        runs.append((sc["name"], simulate(sc["document"], doc["gains"], doc["controller"])))
    Path(path).write_bytes(plot_runs(runs, f"{doc['controller']} tuned gains"))


def cmd_tune(args: argparse.Namespace) -> int:
    from tuner.executor import open_executor
    from tuner.tune import run_tuning

    spec = load_spec_file(args.spec)
    name = Path(args.spec).stem
    with open_executor(args.dask, field="--dask") as executor:
        rep = Reporter({name: spec.budget.max_simulations})
        try:
            doc = run_tuning(spec, progress=rep.for_job(name), executor=executor)
        finally:
            rep.close()
    write_json_atomic(Path(args.output), doc)
    if args.plot:
        plot_gainset(doc, args.plot)
    print("\n".join(summary_lines(doc)))
    print(f"gain set written to {args.output}")
    return 0 if doc["objective"]["feasible"] else 1


# -- batch ----------------------------------------------------------------------------------

def _batch_one(spec_path: str, out_path: str, queue: Any) -> dict[str, Any]:
    from tuner.tune import run_tuning

    name = Path(spec_path).stem
    spec = load_spec_file(spec_path)

    last = [0.0]

    def progress(s: int, best: float | None, **extra: Any) -> None:
        if time.monotonic() - last[0] >= 0.5:  # the parent redraws; no need to flood the pipe
            last[0] = time.monotonic()
            queue.put((name, s, best, extra.get("phase", "")))

    doc = run_tuning(spec, progress=progress)
    write_json_atomic(Path(out_path), doc)
    return {"objective": doc["objective"]["value_rmse_deg"], "feasible": doc["objective"]["feasible"],
            "simulations": doc["search"]["simulations"], "wall_s": doc["provenance"]["wall_s"]}


def collect_specs(inputs: list[str]) -> list[Path]:
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in (".yaml", ".yml", ".json"))
        elif p.exists():
            out.append(p)
        else:
            raise InvalidInput(item, "no such spec file or directory")
    if not out:
        raise InvalidInput("SPEC", "no spec files found")
    return out


def cmd_batch(args: argparse.Namespace) -> int:
    specs = collect_specs(args.specs)
    outdir = Path(args.output)
    outdir.mkdir(parents=True, exist_ok=True)
    rows: list[tuple[str, str, str]] = []
    todo = []
    for p in specs:
        out = outdir / f"{p.stem}.json"
        if out.exists():
            rows.append((p.stem, "skipped", "output exists"))
        else:
            todo.append((p, out))
    failures = 0
    totals = {}
    for p, _ in todo:
        try:
            totals[p.stem] = load_spec_file(p).budget.max_simulations
        except InvalidInput:
            totals[p.stem] = 1  # reported as failed by its worker
    rep = Reporter(totals)
    ctx = multiprocessing.get_context("spawn")  # no fork of a process holding threads / loaded libraries
    with ctx.Manager() as manager, ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=ctx) as pool:
        queue = manager.Queue()
        futures: dict[Future[dict[str, Any]], str] = {pool.submit(_batch_one, str(p), str(o), queue): p.stem for p, o in todo}
        pending = set(futures)
        while pending:
            done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            while not queue.empty():
                rep.update(*queue.get())
            for f in done:
                name = futures[f]
                try:
                    r = f.result()
                    status = "ok" if r["feasible"] else "infeasible"
                    rows.append((name, status, f"rmse {r['objective']:.5g} deg, {r['simulations']} sims, {r['wall_s']:.1f} s"))
                    failures += not r["feasible"]
                except Exception as exc:  # one bad spec must not stop the others
                    failures += 1
                    msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                    rows.append((name, "failed", msg))
                    if os.environ.get("TUNER_DEBUG"):
                        traceback.print_exception(exc)
    rep.close()
    width = max(len(r[0]) for r in rows)
    print(f"{'spec':<{width}}  {'status':<10}  detail")
    for name, status, detail in sorted(rows):
        print(f"{name:<{width}}  {status:<10}  {detail}")
    return 1 if failures else 0


# -- compare --------------------------------------------------------------------------------

def compare_table(docs: dict[str, dict[str, Any]], scenario: str) -> list[dict[str, Any]]:
    rows = []
    for c, doc in docs.items():
        m = doc["metrics"][scenario]
        rows.append({
            "controller": c,
            "rmse_pct": m["rmse_pct"],
            "in_place_angle_err_pct": None if m["final_err_deg"] is None else 100 * abs(m["final_err_deg"]) / 95,
            "time_err_pct": m["time_err_pct"],
            "max_deg": m["max_deg"],
            "u_tv": m["u_tv"],
            "rmse_deg": m["rmse_deg"],
        })
    return rows


def cmd_compare(args: argparse.Namespace) -> int:
    from tuner.jobspec import JobSpec
    from tuner.plots import plot_runs
    from tuner.simulate import simulate
    from tuner.tune import run_tuning

    base = load_spec_file(args.spec)
    outdir = Path(args.output)
    outdir.mkdir(parents=True, exist_ok=True)
    docs: dict[str, dict[str, Any]] = {}
    for c in CONTROLLERS:
        doc_in = base.model_dump(mode="json", by_alias=True) | {"controller": c, "name": f"{base.name}-{c}"}
        if c != base.controller:  # bounds, fixed gains and warm starts name the spec's own controller's gains
            doc_in |= {"bounds": {}, "fixed": {}, "warm_start": []}
        spec = JobSpec.model_validate(doc_in)
        rep = Reporter({c: spec.budget.max_simulations})
        try:
            docs[c] = run_tuning(spec, progress=rep.for_job(c))
        finally:
            rep.close()
        write_json_atomic(outdir / f"{c}.json", docs[c])
    scenario = next(iter(docs["absmc"]["metrics"]))
    rows = compare_table(docs, scenario)
    write_json_atomic(outdir / "compare.json", {"scenario": scenario, "rows": rows})
    lines = [f"# Controllers tuned on {scenario} (same scenarios, same budget)", "",
             "| controller | RMSE % | in-place angle error % | time error % | max angle deg | u_tv m^3/s |",
             "|---|---|---|---|---|---|"]
    fmt = lambda v, f: "n/a" if v is None else format(v, f)  # noqa: E731
    for r in rows:
        lines.append(f"| {r['controller']} | {fmt(r['rmse_pct'], '.4f')} | {fmt(r['in_place_angle_err_pct'], '.4f')} | "
                     f"{fmt(r['time_err_pct'], '.3f')} | {fmt(r['max_deg'], '.4f')} | {fmt(r['u_tv'], '.4g')} |")
    ranking = sorted(rows, key=lambda r: r["rmse_pct"] if r["rmse_pct"] is not None else float("inf"))
    lines += ["", "Ranking by RMSE: " + " < ".join(r["controller"] for r in ranking)]
    (outdir / "compare.md").write_text("\n".join(lines) + "\n")
    sc_doc = docs["absmc"]["provenance"]["scenarios"][0]["document"]
    runs = [(c, simulate(sc_doc, d["gains"], c)) for c, d in docs.items()]
    (outdir / "compare.png").write_bytes(plot_runs(runs, f"tuned controllers on {scenario}"))
    print("\n".join(lines))
    print(f"written: {outdir}/compare.md, compare.json, compare.png and one gain set per controller")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser(
        "tune", help="tune one job spec (JSON/YAML) and write the gain set",
        description="Tune one job spec and write its gain set. Exit codes: 0 a feasible gain set was found; "
        "1 the best one found violates a hard constraint (it is still written, objective.feasible false); "
        "2 bad input (one line naming the field).",
    )
    p.add_argument("spec", metavar="SPEC", help="tuning job spec (JSON/YAML; {} is ABSMC on paper-30m with every default)")
    p.add_argument("-o", "--output", required=True, metavar="OUT.json", help="where to write the gain set (gainset/v1)")
    p.add_argument("--plot", metavar="OUT.png", help="re-simulate the gains on the first four tuning scenarios and plot angle, error, control")
    p.add_argument("--dask", metavar="tcp://HOST:PORT",
                   help="run the simulations on this Dask scheduler's workers (same gains as locally)")
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("batch", help="tune many specs; resumable (existing outputs are skipped)")
    p.add_argument("specs", nargs="+", metavar="SPEC|DIR", help="job spec files, or folders of them (*.json, *.yaml)")
    p.add_argument("-o", "--output", required=True, metavar="OUTDIR",
                   help="folder of the gain sets (OUTDIR/<spec name>.json; a spec whose output exists is skipped)")
    p.add_argument("--jobs", type=int, default=1, help="specs tuned in parallel (each uses 2 threads)")
    p.set_defaults(func=cmd_batch)

    p = sub.add_parser("compare", help="tune all four controllers on the spec's scenarios; table + overlay plot")
    p.add_argument("spec", metavar="SPEC", help="job spec whose scenarios, budget and seed each controller is tuned with")
    p.add_argument("-o", "--output", required=True, metavar="DIR",
                   help="folder for compare.md, compare.json, compare.png and one gain set per controller")
    p.set_defaults(func=cmd_compare)
