"""Benchmark of the physics core on paper-30m with the paper's experimental gains.

Times, in one run on this machine: one compiled rollout (with and without trajectories; the
public `tuner.simulate` call against the native rollout with trajectories; the `rig-30m`
rollout with friction, dead band and delay against the paper-30m one, and each of the three
alone on paper-30m), one exact gradient of rmse_deg (the optimiser's objective) and one exact
Jacobian of (rmse, max angle, final angle) w.r.t. all gains, batch throughput on 1 and 2
threads, and the same model as
per-sample loops with the controller held per sample: the straightforward NumPy loop of the
issue (bench/numpy_loop.py: array state, NumPy RHS, array RK4 with the same substep count) and
the same RHS under scipy `solve_ivp`, which carry the targets; and, for comparison, the
independent pure-Python scalar loop (tests/reference_model.py, `math` on floats, same RK4; faster
than the NumPy one) and its `solve_ivp` variant. Each comparator's rmse_deg is printed next to
the compiled one's (they simulate the same model).

This machine's speed drifts by +-25 % over minutes (a shared VM), so every ratio is measured in
pairs: the compiled rollout is timed right before and after each comparator call (`paired`) and
the ratio is the median over rounds. Run: `.venv/bin/python -m bench.rollout [--rounds N]`.

SIMD lanes (`tuner.lanes`, issue 19): the batch per rollout in lanes against the scalar batch
(`TUNER_SIMD=0`'s path), on the same 1 and 2 threads, on paper-30m and rig-30m, paired the same
way (target: >= 2.5x); then the whole `examples/robust.yaml` and `examples/rig.yaml` commands
(`tuner tune`, fresh processes, the scalar and the SIMD run one after the other, rounds
interleaved) with their walls, simulations, objective, feasibility and validation fraction.
`--simd-only` prints just these rows (and the per-preset agreement of the metrics),
`--no-examples` leaves the commands out (minutes each), `--examples-only` runs only them;
`--no-wall-cap` lifts the jobs' `max_wall_s` (both modes then run the whole simulation budget),
`--seed N` replaces the jobs' seed, `--example SPEC` runs one job, `--keep DIR` keeps the gain
sets; each job's rows end with the SIMD run's tuned gains on the job's tuning and validation
scenarios, SIMD against scalar (`--optimum SPEC GAINSET` alone does that for any gain set).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

import tuner
from bench.numpy_loop import simulate_numpy
from models.metrics import SUMMARY
from models.scenario import Scenario, preset
from tests.reference_model import simulate_reference
from tuner.gains import gain_vector, parse_gains
from tuner.rollout import DEFAULT_SUBSTEPS, CompiledModel, Inputs
from tuner.simulate import Prepared, prepare

R = TypeVar("R")


def best_of_with_result(fn: Callable[[], R], repeat: int) -> tuple[float, R]:
    """Best wall time of ``repeat`` calls after one warm-up call, and the last call's result."""
    result = fn()  # warm
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result


def best_of(fn: Callable[[], object], repeat: int) -> float:
    return best_of_with_result(fn, repeat)[0]


def paired(
    slow: Callable[[], R], fast: Callable[[], object], rounds: int, slow_repeat: int = 1, fast_repeat: int = 20
) -> tuple[float, float, R]:
    """Side by side on this noisy, shared machine: after a warm-up call of each, `rounds` times
    (best of `fast_repeat` `fast` calls, best of `slow_repeat` `slow` calls, best of
    `fast_repeat` `fast` calls); returns the median `slow` time, the median over rounds of
    slow / fast (the faster of the two `fast` bests around it: all measured within a couple of
    seconds), and the last `slow` result."""
    result = slow()
    fast()
    times, ratios = [], []
    for _ in range(rounds):
        before = best_of(fast, fast_repeat)
        t = math.inf
        for _ in range(slow_repeat):
            t0 = time.perf_counter()
            result = slow()
            t = min(t, time.perf_counter() - t0)
        base = min(before, best_of(fast, fast_repeat))
        times.append(t)
        ratios.append(t / base)
    return statistics.median(times), statistics.median(ratios), result


def rig_effects_alone() -> list[tuple[str, Scenario]]:
    """paper-30m with one of rig-30m's effects: its friction, its dead band, its 1-sample delay."""
    rig = preset("rig-30m").document()
    out = []
    for label, change in (
        ("friction", {"friction": rig["friction"]}),
        ("dead band", {"valve": rig["valve"]}),
        ("1-sample delay", {"control_delay_samples": rig["control_delay_samples"]}),
    ):
        doc = preset("paper-30m").document() | change | {"name": f"paper-30m-{label.replace(' ', '-')}"}
        out.append((label, Scenario.model_validate(doc)))
    return out


SIMD_TARGET = 2.5
EXAMPLES = ("examples/robust.yaml", "examples/rig.yaml")


def simd_rows(batch: int, rounds: int) -> None:
    """Batch per rollout, SIMD lanes against the scalar batch, on 1 and 2 threads (paired)."""
    print(f"batch of {batch} candidates (the paper's experimental gains, scaled), SIMD lanes (tuner.lanes) "
          f"against the scalar batch (TUNER_SIMD=0), paired, median of {rounds} rounds")
    print(f"{'what':<52} {'scalar':>10} {'SIMD':>10}  ratio")
    gains = parse_gains("absmc", tuner.PAPER_EXPERIMENT_GAINS)
    g = gain_vector("absmc", gains)
    G = np.column_stack([g * (1 + 0.01 * (k % 16 - 8)) for k in range(batch)])
    for name in ("paper-30m", "rig-30m"):
        p = prepare(preset(name), "absmc")
        m, i = p.model, p.inputs
        if m.lanes() is None:
            print(f"{name}: no SIMD lanes on this machine (TUNER_SIMD=0, no AVX2/FMA or no compiler)")
            continue
        S_simd, S_scalar = m.summaries(G, i, simd=True), m.summaries(G, i, simd=False)
        worst = float(np.max(np.abs(S_simd[0] / S_scalar[0] - 1)))
        for threads in (1, 2):

            def run_batch(simd: bool, m: CompiledModel = m, i: Inputs = i, threads: int = threads) -> object:
                return m.summaries(G, i, threads, simd=simd)

            t_scalar, ratio, _ = paired(lambda: run_batch(False), lambda: run_batch(True), rounds, 1, 1)
            ok = "meets" if ratio >= SIMD_TARGET else "MISSES"
            print(f"{name + f', {threads} thread' + ('s' if threads > 1 else '') + ', per rollout':<52} "
                  f"{t_scalar / batch * 1e3:>7.3f} ms {t_scalar / ratio / batch * 1e3:>7.3f} ms  "
                  f"{ratio:.2f}x ({ok} >= {SIMD_TARGET}x)")
        print(f"{'  rmse_deg, SIMD against scalar, worst over the batch':<52} {worst:>21.1e} relative")


def agreement_rows(batch: int) -> None:
    """Per preset, the worst relative difference of each metric, SIMD lane against the scalar
    rollout of the same gains, over the batch (the paper's experimental gains scaled by up to
    +-8 %, and the simulation gains)."""
    names = ("rmse_deg", "max_deg", "final_err_deg", "max_abs_err_deg", "u_tv", "t_in_place_s")
    g = gain_vector("absmc", parse_gains("absmc", tuner.PAPER_EXPERIMENT_GAINS))
    cols = [g * (1 + 0.01 * (k % 16 - 8)) for k in range(batch - 1)]
    G = np.column_stack([*cols, gain_vector("absmc", parse_gains("absmc", tuner.PAPER_SIMULATION_GAINS))])
    print(f"\nmetrics, SIMD lane against scalar rollout, worst relative difference over {batch} gain sets")
    print(f"{'preset':<14}" + "".join(f"{n:>16}" for n in names))
    for name in ("paper-ideal", "paper-30m", "paper-50m", "rig-30m"):
        p = prepare(preset(name), "absmc")
        if p.model.lanes() is None:
            continue
        A, B = (p.model.summaries(G, p.inputs, simd=simd) for simd in (True, False))
        worst = dict.fromkeys(names, 0.0)
        for j in range(batch):
            a, b = p.metrics(A[:, j]), p.metrics(B[:, j])
            for n in names:
                if a[n] is not None and b[n] is not None and a[n] != b[n]:
                    worst[n] = max(worst[n], abs(a[n] - b[n]) / max(abs(b[n]), 1e-300))
        print(f"{name:<14}" + "".join(f"{worst[n]:>16.1e}" for n in names))


def run_example(spec: str, simd: bool, out: Path) -> dict[str, Any]:
    """One fresh `tuner tune SPEC` process with SIMD on or off: its wall and what it found."""
    env = dict(os.environ, TUNER_SIMD="1" if simd else "0")
    exe = Path(sys.executable).with_name("tuner")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "tuner.cli"]
    out.unlink(missing_ok=True)
    t0 = time.perf_counter()
    proc = subprocess.run([*cmd, "tune", spec, "-o", str(out)], capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1) or not out.exists():  # 1: no feasible gain set (written)
        raise SystemExit(f"tuner tune {spec} failed ({proc.returncode}): {proc.stderr.strip().splitlines()[-3:]}")
    doc = json.loads(out.read_text())
    val = doc.get("validation") or {}
    return {
        "wall_s": wall, "simulations": doc["search"]["simulations"], "rmse_deg": doc["objective"]["value_rmse_deg"],
        "feasible": doc["objective"]["feasible"], "validation": val.get("hard_constraints_met_fraction"),
        "gains": doc["gains"],
    }


def optimum_differences(spec_path: str, gains: dict[str, float]) -> dict[str, float]:
    """The tuned gains of a job on its tuning and validation scenarios, SIMD against scalar:
    the worst relative difference of rmse_deg, of the other continuous metrics, the number of
    runs whose t_in_place moved, and of (run, hard constraint) verdicts that differ."""
    from models.yaml_numbers import load_yaml
    from tuner.jobspec import parse_job
    from tuner.objective import scenario_violations
    from tuner.tune import tuning_scenarios, validation_scenarios

    spec = parse_job(load_yaml(Path(spec_path).read_text()))
    g = gain_vector(spec.controller, parse_gains(spec.controller, gains))[:, None]
    out = {"runs": 0.0, "rmse_deg": 0.0, "other": 0.0, "t_in_place_moved": 0.0, "verdicts_differ": 0.0}
    for sc in tuning_scenarios(spec) + validation_scenarios(spec):
        p = prepare(sc, spec.controller, spec.substeps or DEFAULT_SUBSTEPS)
        a, b = (p.metrics(p.model.summaries(g, p.inputs, simd=simd)[:, 0]) for simd in (True, False))
        out["runs"] += 1
        if a["diverged"] or b["diverged"]:
            out["verdicts_differ"] += a["diverged"] != b["diverged"]
            continue
        for k in ("rmse_deg", "max_deg", "final_err_deg", "max_abs_err_deg", "u_tv", "sat_frac"):
            d = abs(a[k] - b[k]) / max(abs(b[k]), 1e-300)
            key = "rmse_deg" if k == "rmse_deg" else "other"
            out[key] = max(out[key], d)
        out["t_in_place_moved"] += a["t_in_place_s"] != b["t_in_place_s"]
        va, vb = (scenario_violations(sc, m, spec.constraints) for m in (a, b))
        out["verdicts_differ"] += sum((va[k] > 0) != (vb[k] > 0) for k in vb)
    return out


def example_rows(
    rounds: int, wall_cap: bool = True, keep: Path | None = None, seed: int | None = None, only: str | None = None
) -> None:
    """The example jobs' commands, scalar then SIMD in each round (a fresh process each).
    `wall_cap=False`: the jobs with their `budget.max_wall_s` raised to an hour, so that both
    modes run the whole simulation budget (on a loaded machine the scalar run otherwise stops at
    the wall cap with fewer simulations). `keep`: a directory for the gain sets; `seed`: the jobs'
    `seed` replaced (the search's own spread against SIMD's last-bit changes); `only`: one job."""
    from models.yaml_numbers import dump_yaml, load_yaml

    cap = ("" if wall_cap else " (budget.max_wall_s raised to 3600 s)") + ("" if seed is None else f" (seed {seed})")
    print(f"\nwhole `tuner tune` commands{cap}, scalar (TUNER_SIMD=0) and SIMD one after the other, {rounds} round(s)")
    print(f"{'job':<22} {'mode':<7} {'wall':>8} {'sims':>7} {'rmse_deg':>10} {'feasible':>8} {'valid.':>7}  ratio")
    with tempfile.TemporaryDirectory() as tmp:
        for example in EXAMPLES if only is None else (only,):
            spec = example
            if not wall_cap or seed is not None:
                doc = load_yaml(Path(example).read_text())
                if not wall_cap:
                    doc["budget"] = {**doc.get("budget", {}), "max_wall_s": 3600}
                if seed is not None:
                    doc["seed"] = seed
                spec = str(Path(tmp, Path(example).name))
                Path(spec).write_text(dump_yaml(doc))
            out = Path(tmp, "gainset.json")
            runs: dict[bool, list[dict[str, Any]]] = {False: [], True: []}
            for _ in range(rounds):
                for simd in (False, True):
                    runs[simd].append(run_example(spec, simd, out))
                    if keep is not None:
                        keep.mkdir(parents=True, exist_ok=True)
                        tag = f"{Path(example).stem}{'' if seed is None else f'-seed{seed}'}-{'simd' if simd else 'scalar'}"
                        (keep / f"{tag}.json").write_text(out.read_text())
            for simd in (False, True):
                r = runs[simd][-1]
                wall = statistics.median(float(x["wall_s"]) for x in runs[simd])
                ratio = statistics.median(float(a["wall_s"]) / float(b["wall_s"]) for a, b in zip(runs[False], runs[True], strict=True))
                note = f"scalar/SIMD {ratio:.2f}x" if simd else ""
                rmse = r["rmse_deg"]
                print(f"{example:<22} {'SIMD' if simd else 'scalar':<7} {wall:>7.1f}s {r['simulations']:>7} "
                      f"{rmse if rmse is None else f'{rmse:.6f}':>10} {r['feasible']!s:>8} {r['validation']!s:>7}  {note}")
            d = optimum_differences(spec, dict(runs[True][-1]["gains"]))
            print(f"  the SIMD run's gains on its {d['runs']:.0f} tuning and validation scenarios, SIMD against scalar: "
                  f"rmse_deg {d['rmse_deg']:.1e}, other metrics {d['other']:.1e} relative at worst; "
                  f"t_in_place moved in {d['t_in_place_moved']:.0f}, constraint verdicts differ in {d['verdicts_differ']:.0f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=3, help="paired rounds per per-sample comparator")
    ap.add_argument("--simd-rounds", type=int, default=7, help="paired rounds of the SIMD batch rows")
    ap.add_argument("--example-rounds", type=int, default=1, help="rounds of the example commands")
    ap.add_argument("--simd-only", action="store_true", help="only the SIMD rows")
    ap.add_argument("--no-examples", action="store_true", help="leave out the example commands")
    ap.add_argument("--no-wall-cap", action="store_true", help="the example jobs without their wall cap (3600 s)")
    ap.add_argument("--keep", type=Path, help="keep the example runs' gain sets in this directory")
    ap.add_argument("--examples-only", action="store_true", help="only the example commands")
    ap.add_argument("--seed", type=int, help="the example jobs with this seed instead of theirs")
    ap.add_argument("--example", choices=EXAMPLES, help="only this example job")
    ap.add_argument("--optimum", nargs=2, metavar=("SPEC", "GAINSET"),
                    help="only: a gain set's metrics on its job's scenarios, SIMD against scalar")
    args = ap.parse_args()
    if args.optimum:
        spec, gainset = args.optimum
        print(optimum_differences(spec, json.loads(Path(gainset).read_text())["gains"]))
        return
    if args.examples_only:
        example_rows(args.example_rounds, not args.no_wall_cap, args.keep, args.seed, args.example)
        return
    if args.simd_only:
        simd_rows(args.batch, args.simd_rounds)
        agreement_rows(args.batch)
        if not args.no_examples:
            example_rows(args.example_rounds, not args.no_wall_cap, args.keep, args.seed, args.example)
        return

    sc = preset("paper-30m")
    gains = parse_gains("absmc", tuner.PAPER_EXPERIMENT_GAINS)
    prep = prepare(sc, "absmc")
    m, i = prep.model, prep.inputs
    g = gain_vector("absmc", gains)
    G = np.column_stack([g * (1 + 0.01 * k) for k in range(args.batch)])

    def rollout() -> object:
        return m.summary_of(g, i)  # the direct native call: the tuner's path

    t_roll, (summary, _) = best_of_with_result(lambda: m.rollout(g, i.p, i.cols, i.lim), args.repeat)
    t_sum = best_of(rollout, args.repeat)
    # The notebook call (validation, compiled model lookup, trajectories, metrics, certificate)
    # against the native rollout with trajectories it wraps.
    t_traj = best_of(lambda: m.rollout_of(g, i), args.repeat)
    t_public, r_public, _ = paired(lambda: tuner.simulate("paper-30m", gains), lambda: m.rollout_of(g, i), 7, 10, 10)
    # The rig effects of spec section 12 (friction, dead band, 1-sample delay) against paper-30m.
    rig = prepare(preset("rig-30m"), "absmc")
    t_rig, r_rig, rig_summary = paired(lambda: rig.model.summary_of(g, rig.inputs), rollout, 7, 10, 10)
    # Each effect of rig-30m alone on paper-30m: where the rig's extra time goes.
    alone: list[tuple[str, float, str, float | None]] = []
    for label, effect in rig_effects_alone():
        e = prepare(effect, "absmc")

        def run_effect(e: Prepared = e) -> object:
            return e.model.summary_of(g, e.inputs)

        t_e, r_e, _ = paired(run_effect, rollout, 5, 10, 10)
        alone.append((f"  {label} alone (rig-30m's) -> metrics", t_e, f"{r_e:.2f}x the paper-30m one", None))
    t_grad, r_grad, _ = paired(lambda: m.gradient_of(g, i), rollout, 7, slow_repeat=5)
    t_jac, r_jac, _ = paired(lambda: m.jacobian_of(g, i), rollout, 5, slow_repeat=5)
    # 2 threads against 1 thread, paired the same way: throughput = 1 / median(t_2 / t_1).
    t_b2, q_batch, _ = paired(lambda: m.summaries(G, i, threads=2, simd=False),
                              lambda: m.summaries(G, i, threads=1, simd=False), 11, 3, 3)
    r_batch = 1 / q_batch
    t_b2 /= args.batch
    t_b1 = t_b2 * r_batch
    doc = sc.document()
    k = args.rounds
    t_arr, q_arr, r_arr = paired(lambda: simulate_numpy(doc, gains, substeps=DEFAULT_SUBSTEPS), rollout, k)
    t_arr_ivp, q_arr_ivp, r_arr_ivp = paired(lambda: simulate_numpy(doc, gains, integrator="solve_ivp"), rollout, k)
    t_np, q_np, r_np = paired(lambda: simulate_reference(doc, gains, substeps=DEFAULT_SUBSTEPS), rollout, k)
    t_ivp, q_ivp, r_ivp = paired(lambda: simulate_reference(doc, gains, integrator="solve_ivp"), rollout, k)
    rmse_c = float(summary[SUMMARY.index("rmse_deg")])

    def slower(q: float, target: int | None) -> str:
        return f"{q:.0f}x slower than one compiled rollout" + (f" (target >= {target})" if target else "")

    rows: list[tuple[str, float, str, float | None]] = [
        ("compiled rollout -> metrics (native call)", t_sum, "the base of the ratios", rmse_c),
        ("compiled rollout + trajectories (CasADi call)", t_roll, "", rmse_c),
        ("compiled rollout + trajectories (native call)", t_traj, "", rmse_c),
        ("tuner.simulate (public call, trajectories)", t_public,
         f"{r_public:.2f}x the native trajectories row (target <= 1.5)", rmse_c),
        ("rig-30m rollout -> metrics (native call)", t_rig, f"{r_rig:.2f}x the paper-30m one (target <= 1.3)",
         float(rig_summary[SUMMARY.index("rmse_deg")])),
        *alone,
        ("exact gradient, d rmse / d 11 gains", t_grad, f"{r_grad:.2f}x one rollout (target <= 4)", None),
        ("exact Jacobian, 3 signals x 11 gains", t_jac, f"{r_jac:.2f}x one rollout", None),
        ("batch (scalar), 1 thread, per rollout", t_b1, "", None),
        ("batch (scalar), 2 threads, per rollout", t_b2, f"throughput {r_batch:.2f}x single-core (target >= 1.6)", None),
        ("NumPy per-sample loop (bench/numpy_loop.py)", t_arr, slower(q_arr, 300), r_arr["metrics"]["rmse_deg"]),
        ("scipy solve_ivp, NumPy RHS (bench/numpy_loop.py)", t_arr_ivp, slower(q_arr_ivp, 1000),
         r_arr_ivp["metrics"]["rmse_deg"]),
        ("pure-Python scalar loop (tests/reference_model.py)", t_np, slower(q_np, None) + " (no target: not NumPy)", r_np["metrics"]["rmse_deg"]),
        ("scipy solve_ivp, pure-Python scalar RHS", t_ivp, slower(q_ivp, None) + " (no target)", r_ivp["metrics"]["rmse_deg"]),
    ]
    print(f"paper-30m, experimental gains, {sc.n_samples + 1} samples, RK4 substeps {DEFAULT_SUBSTEPS}")
    print(f"{'what':<52} {'time':>12}  {'rmse_deg':>12} {'vs compiled':>11}  ratio")
    for name, t, note, rmse in rows:
        if name.startswith("rig-30m"):  # another scenario: its own rmse, no comparison
            print(f"{name:<52} {t * 1e3:>9.3f} ms  {rmse:>12.9f} {'':>11}  {note}")
            continue
        if name.startswith("  "):  # an effect alone: another scenario, timing only
            print(f"{name:<52} {t * 1e3:>9.3f} ms  {'':>24}  {note}")
            continue
        err = f"{'':>24}" if rmse is None else f"{rmse:>12.9f} {rmse / rmse_c - 1:>+11.1e}"
        print(f"{name:<52} {t * 1e3:>9.3f} ms  {err}  {note}")
    print()
    simd_rows(args.batch, args.simd_rounds)
    agreement_rows(args.batch)
    if not args.no_examples:
        example_rows(args.example_rounds, not args.no_wall_cap, args.keep, args.seed, args.example)

if __name__ == "__main__":
    main()
