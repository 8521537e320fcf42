"""The ABSMC gains tuned directly on each of the tests' rigs (``tests/rigs.py``, issue 17).

What a rig allows: the search runs on the rig itself, i.e. on the tests' independent reference
simulator with the rig's unmodelled effects, not on the product's model. It searches the nine
ABSMC gains (k1 k2 k3 c1 c2 tau2 tau3 tau4 b) and the switching term (eta, phi_b), every one on
a log scale inside the product's default bounds (``tuner.jobspec.DEFAULT_BOUNDS``; the tau lower
ends a few decades further down, where adaptation is as good as off), minimising the rig's
rmse subject to the hard constraints (max angle <= 95.2 deg, final angle in [94.8, 95.2] deg, no
divergence), ``u_tv <= 0.3`` and Q positive definite (spec section 8, ``models.certificate``).
Constraints enter as penalties, with small margins during the search (``MARGIN_DEG``,
``U_TV_SEARCH``) because the final judgement is at converged substeps.

1. CMA-ES (the ``cmaes`` package) from the paper's experimental gains (tau tiny, eta tiny), at
   ``--cma-substeps`` RK4 substeps;
2. Nelder-Mead from the best point, at ``--nm-substeps``;
3. ``tests.rigs.judge`` (converged substeps) on the best candidates in order until one keeps
   every constraint; that one is stored in ``tests/rigs/<name>.json`` with its metrics, the
   paper's experimental gains judged on the same rig, the certificate, the evaluations, the wall
   time and the command.

Run: ``PYTHONPATH=. .venv/bin/python -m bench.rig_optimum [--rig NAME ...] [--skip-existing]``
``[--starts stored] [--bench SUMMARY.json] [--keep-better]`` (the last three: a search again from
the stored optima and a campaign bench's deployed gains, stored only where it beats the stored one)
(no ``--rig``: every rig, in-family first, unseen last). One process; ~5-10 minutes per rig here.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from cmaes import CMA
from scipy.optimize import minimize

from models.certificate import certify
from tests.reference_model import design_thetas
from tests.rigs import (
    FINAL_HIGH_DEG,
    IN_FAMILY,
    MAX_ANGLE_DEG,
    OUTSIDE,
    RIGS,
    RIGS_DIR,
    U_TV_MAX,
    UNSEEN,
    get_rig,
    judge,
    paper_gains,
    run,
)

# name, low, high: searched as log10 between the bounds.
PARAMS: tuple[tuple[str, float, float], ...] = (
    ("k1", 10.0, 5000.0),
    ("k2", 10.0, 5000.0),
    ("k3", 1.0, 5000.0),
    ("c1", 1.0, 2000.0),
    ("c2", 1.0, 2000.0),
    ("b", 10.0, 1e4),
    ("tau2", 1e-5, 1e5),
    ("tau3", 1e-3, 1e8),
    ("tau4", 1e-7, 1e3),
    ("eta", 1e-1, 1e3),
    ("phi_b", 1e-2, 10.0),
)
# The start: the paper's experimental gains, adaptation and switching term tiny.
START = dict(paper_gains(), tau2=1e-3, tau3=1e-1, tau4=1e-5, eta=1.0, phi_b=1.0)
MARGIN_DEG = 0.005  # kept to 95.2 deg and to the final band while searching
U_TV_SEARCH = 0.295
PENALTY = 10.0  # per deg (or m^3/s) of violation, on top of the rmse in deg
FAILED = 100.0  # diverged / not admissible
TH1 = design_thetas(RIGS["in-family"].scenario["nominal"])[0]


def to_gains(x: np.ndarray) -> dict[str, float]:
    out = {}
    for xi, (name, lo, hi) in zip(x, PARAMS, strict=True):
        a, b = math.log10(lo), math.log10(hi)
        out[name] = float(10 ** (a + float(np.clip(xi, 0.0, 1.0)) * (b - a)))
    return out


def to_x(gains: dict[str, float]) -> np.ndarray:
    x = []
    for name, lo, hi in PARAMS:
        a, b = math.log10(lo), math.log10(hi)
        x.append((math.log10(gains[name]) - a) / (b - a))
    return np.clip(np.array(x), 0.0, 1.0)


def admissible(gains: dict[str, float]) -> bool:
    return certify("absmc", gains, TH1).admissible


def penalised(metrics: dict[str, Any]) -> float:
    """The rmse plus penalties for each constraint broken (with the search margins)."""
    if metrics["diverged"] or metrics["rmse_deg"] is None or metrics["max_deg"] is None:
        return FAILED
    viol = max(0.0, metrics["max_deg"] - (MAX_ANGLE_DEG - MARGIN_DEG))
    viol += max(0.0, abs(metrics["final_err_deg"]) - (FINAL_HIGH_DEG - 95.0 - MARGIN_DEG))
    viol += max(0.0, metrics["u_tv"] - U_TV_SEARCH)
    return metrics["rmse_deg"] + PENALTY * viol


class Search:
    """The objective on one rig, with a log of every evaluation."""

    def __init__(self, rig: str) -> None:
        self.rig = rig
        self.history: list[tuple[float, dict[str, float], int]] = []
        self.evaluations = 0

    def __call__(self, x: np.ndarray, substeps: int) -> float:
        gains = to_gains(x)
        if not admissible(gains):
            return FAILED + 1.0
        self.evaluations += 1
        f = penalised(run(self.rig, gains, substeps=substeps)["metrics"])
        self.history.append((f, gains, substeps))
        return f

    def best(self) -> tuple[float, dict[str, float]]:
        f, g, _ = min(self.history, key=lambda h: h[0])
        return f, g


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def _inside(gains: dict[str, float]) -> dict[str, float]:
    """``gains`` inside the search's bounds (a gain left out, e.g. the switching term, or zero, e.g.
    an adaptation rate switched off, at its start value or lower bound)."""
    return {p: min(max(gains.get(p, START[p]) or lo, lo), hi) for p, lo, hi in PARAMS}


def start_points(starts: str, directory: Path, rig: str | None = None,
                 bench: list[Path] | None = None) -> dict[str, dict[str, float]]:
    """The candidate starts: the paper's experimental gains, with ``starts="stored"`` also every
    optimum stored in ``directory`` (of this rig and of the others), and the gains every round of
    the ``bench`` summaries (``python -m bench.campaign --out``) deployed on ``rig``: a campaign's
    gains that beat the stored optimum on its own rig say the stored one is not the rig's best."""
    out = {"paper": START}
    if starts == "stored":
        for other in RIGS:
            path = directory / f"{other}.json"
            if path.exists():
                out[f"stored:{other}"] = _inside(json.loads(path.read_text())["gains"])
    for summary in bench or []:
        for row in json.loads(summary.read_text())["rows"]:
            if row["rig"] == rig and row.get("gains") and row.get("ok_on_rig"):
                out[f"campaign:{summary.name}:round-{row['round']}"] = _inside(row["gains"])
    return out


def optimise(name: str, *, cma_evals: int, nm_evals: int, cma_substeps: int, nm_substeps: int,
             seed: int, sigma: float, starts: dict[str, dict[str, float]] | None = None) -> dict[str, Any]:
    rig = get_rig(name)
    t0 = time.time()
    search = Search(name)
    starts = starts or {"paper": START}
    scored = {label: search(to_x(g), cma_substeps) for label, g in starts.items()}
    start_label = min(scored, key=lambda k: scored[k])
    log(f"{name}: starts {', '.join(f'{k} {v:.5f}' for k, v in scored.items())}; from {start_label}")
    x0 = to_x(starts[start_label])
    opt = CMA(mean=x0, sigma=sigma, bounds=np.array([[0.0, 1.0]] * len(PARAMS)), seed=seed)
    generation = 0
    while search.evaluations < cma_evals:
        sols = []
        for _ in range(opt.population_size):
            x = opt.ask()
            sols.append((x, search(x, cma_substeps)))
        opt.tell(sols)
        generation += 1
        log(f"{name}: cma generation {generation}, {search.evaluations} evaluations, best {search.best()[0]:.6f}")
    cma_done = search.evaluations
    f_cma, g_cma = search.best()

    x_nm = to_x(g_cma)
    simplex = [x_nm] + [np.clip(x_nm + 0.04 * np.eye(len(PARAMS))[i], 0.0, 1.0) for i in range(len(PARAMS))]
    # Where a start sits on the upper bound the step goes the other way (a degenerate simplex
    # otherwise).
    for i in range(len(PARAMS)):
        if simplex[i + 1][i] == x_nm[i]:
            simplex[i + 1][i] = x_nm[i] - 0.04
    minimize(lambda x: search(x, nm_substeps), x_nm, method="Nelder-Mead",
             bounds=[(0.0, 1.0)] * len(PARAMS),
             options={"maxfev": nm_evals, "initial_simplex": np.array(simplex), "xatol": 1e-4, "fatol": 1e-7})
    log(f"{name}: nelder-mead done, {search.evaluations} evaluations, best {search.best()[0]:.6f}")

    # Judge the best candidates (each gain set once, finer substeps first) until one holds.
    seen: set[tuple[float, ...]] = set()
    ranked = sorted(search.history, key=lambda h: (h[0], -h[2]))
    chosen, verdict, judged = None, None, 0
    for f, gains, _ in ranked:
        key = tuple(gains[p] for p, _, _ in PARAMS)
        if key in seen or f >= FAILED:
            continue
        seen.add(key)
        judged += 1
        m = judge(name, gains)
        log(f"{name}: judged #{judged}: search {f:.6f}, rig rmse {m['rmse_deg']}, max {m['max_deg']}, "
            f"u_tv {m['u_tv']}, ok {m['ok']} ({m['substeps']} substeps)")
        if m["ok"]:
            chosen, verdict = gains, m
            break
        if judged >= 20:
            break
    # A campaign's deployed gains are judged at converged substeps too: the search scores its starts
    # at its own substeps, where gains the rig holds at converged ones can look far worse (unseen-50m's
    # round-1 gains: 0.0054 deg converged, 0.046 at 4 substeps); the best that holds is stored.
    picked = "search"
    for label, g in starts.items():
        if not label.startswith("campaign:"):
            continue
        m = judge(name, g)
        log(f"{name}: judged start {label}: rig rmse {m['rmse_deg']}, max {m['max_deg']}, u_tv {m['u_tv']}, ok {m['ok']}")
        if m["ok"] and (verdict is None or m["rmse_deg"] < verdict["rmse_deg"]):
            chosen, verdict, picked = g, m, label
    wall = time.time() - t0
    paper = judge(name, paper_gains())
    cert = certify("absmc", chosen, TH1).document() if chosen is not None else None
    return {
        "rig": name,
        "kind": rig.kind,
        "description": rig.description,
        "controller": "absmc",
        "gains": chosen,
        "metrics": verdict,
        "certificate": cert,
        "paper_experimental": {"gains": paper_gains(), "metrics": paper},
        "evaluations": search.evaluations,
        "wall_time_s": round(wall, 1),
        "search": {
            "method": "CMA-ES (cmaes) then Nelder-Mead (scipy), log10 scale, penalties",
            "cma_evaluations": cma_done, "cma_substeps": cma_substeps, "cma_best": f_cma,
            "cma_sigma": sigma, "seed": seed,
            "nm_evaluations": search.evaluations - cma_done, "nm_substeps": nm_substeps,
            "bounds": {p: [lo, hi] for p, lo, hi in PARAMS}, "start": starts[start_label],
            "start_from": start_label, "starts_scored": scored, "stored_from": picked,
            "margin_deg": MARGIN_DEG, "u_tv_search": U_TV_SEARCH, "u_tv_max": U_TV_MAX,
            "judged_candidates": judged,
        },
        "command": " ".join(["python -m bench.rig_optimum", "--rig", name, "--cma-evals", str(cma_evals),
                             "--nm-evals", str(nm_evals), "--cma-substeps", str(cma_substeps),
                             "--nm-substeps", str(nm_substeps), "--seed", str(seed), "--sigma", str(sigma)]),
    }


def table(directory: Path) -> str:
    """A markdown table of the stored optima against the paper's experimental gains."""
    lines = ["| rig | kind | paper's gains rmse / max [deg], u_tv, broken | optimum rmse / max [deg] | optimum u_tv | "
             "ratio | evaluations | wall [s] |", "|---|---|---|---|---|---|---|---|"]
    for name in RIGS:
        path = directory / f"{name}.json"
        if not path.exists():
            lines.append(f"| {name} | {RIGS[name].kind} | (not computed) | | | | | |")
            continue
        d = json.loads(path.read_text())
        m, p = d["metrics"], d["paper_experimental"]["metrics"]
        broken = ", ".join(k for k, ok in p["constraints"].items() if not ok) or "none"
        lines.append(f"| {name} | {d['kind']} | {p['rmse_deg']:.4f} / {p['max_deg']:.3f}, {p['u_tv']:.3f}, {broken} | "
                     f"{m['rmse_deg']:.4f} / {m['max_deg']:.3f} | {m['u_tv']:.3f} | "
                     f"{p['rmse_deg'] / m['rmse_deg']:.1f}x | {d['evaluations']} | {d['wall_time_s']:.0f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", action="append", choices=list(RIGS), help="a rig (repeatable; default: all)")
    ap.add_argument("--skip-existing", action="store_true", help="skip rigs with a stored optimum")
    ap.add_argument("--cma-evals", type=int, default=280, help="CMA-ES simulations (default 280)")
    ap.add_argument("--nm-evals", type=int, default=100, help="Nelder-Mead simulations (default 100)")
    ap.add_argument("--cma-substeps", type=int, default=4, help="RK4 substeps in the CMA-ES phase")
    ap.add_argument("--nm-substeps", type=int, default=8, help="RK4 substeps in the Nelder-Mead phase")
    ap.add_argument("--seed", type=int, default=0, help="CMA-ES seed")
    ap.add_argument("--sigma", type=float, default=0.12, help="CMA-ES step (in the [0, 1] scaled space)")
    ap.add_argument("--out", type=Path, default=RIGS_DIR, help="where to store <rig>.json (default tests/rigs)")
    ap.add_argument("--starts", choices=("paper", "stored"), default="paper",
                    help="CMA-ES from the paper's gains, or from the best of them and every stored optimum")
    ap.add_argument("--bench", type=Path, action="append", default=[], metavar="SUMMARY.json",
                    help="also start from the gains each round of this `bench.campaign` summary deployed on the rig "
                         "(and held there; repeatable)")
    ap.add_argument("--keep-better", action="store_true",
                    help="replace a stored optimum only by a better one (lower rmse on the rig)")
    ap.add_argument("--table", action="store_true", help="print the stored optima as a table, compute nothing")
    args = ap.parse_args()
    if args.table:
        print(table(args.out))
        return 0
    names = args.rig or [*IN_FAMILY, *OUTSIDE, *UNSEEN]
    args.out.mkdir(parents=True, exist_ok=True)
    failures = 0
    for name in names:
        path = args.out / f"{name}.json"
        if args.skip_existing and path.exists():
            log(f"{name}: stored, skipped")
            continue
        res = optimise(name, cma_evals=args.cma_evals, nm_evals=args.nm_evals, cma_substeps=args.cma_substeps,
                       nm_substeps=args.nm_substeps, seed=args.seed, sigma=args.sigma,
                       starts=start_points(args.starts, args.out, name, args.bench))
        if args.starts != "paper":
            res["command"] += f" --starts {args.starts}"
        res["command"] += "".join(f" --bench {b}" for b in args.bench)
        if path.exists():
            before = json.loads(path.read_text())
            res["previous"] = {k: before.get(k) for k in ("gains", "metrics", "evaluations", "wall_time_s", "command")}
            if args.keep_better and res["gains"] is not None and res["metrics"]["rmse_deg"] >= before["metrics"]["rmse_deg"]:
                log(f"{name}: {res['metrics']['rmse_deg']:.5f} deg does not beat the stored "
                    f"{before['metrics']['rmse_deg']:.5f}; kept")
                continue
        if res["gains"] is None:
            log(f"{name}: no candidate kept every constraint at converged substeps; nothing stored")
            failures += 1
            continue
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(res, indent=2) + "\n")
        os.replace(tmp, path)
        m, p = res["metrics"], res["paper_experimental"]["metrics"]
        log(f"{name}: stored {path}: rmse {m['rmse_deg']:.5f} deg, max {m['max_deg']:.4f}, u_tv {m['u_tv']:.4f} "
            f"(paper's: {p['rmse_deg']:.5f}, {p['max_deg']:.4f}); {res['evaluations']} evaluations, "
            f"{res['wall_time_s']:.0f} s")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
