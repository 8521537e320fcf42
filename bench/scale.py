"""Scale-out: the Dask executor against local threads, in one run on this machine.

1. Per-task overhead: tiles of 1, 10, 100 and 1000 ms of rollouts (paper-30m), the same tiles
   on the local threads (2) and on a 2-worker `LocalCluster` (processes, 1 thread each):
   wall times and the overhead per task beyond the ideal `tiles x duration / 2`.
2. A robust job over 200 Monte-Carlo scenarios (worst case), the same search on local threads
   and on the 2-worker cluster: the search's wall time and simulations/s (same gains checked);
   and a call of one 1 ms tile, which stays in-process.
3. A projection (not a measurement) of that job on 16 and 64 workers from the measured per-tile
   overhead and driver time per batch.

Run: `.venv/bin/python -m bench.scale [--budget 16000] [--draws 199]`.
"""

from __future__ import annotations

import argparse
import copy
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from tuner.executor import (
    SUMMARY_KERNEL,
    DaskExecutor,
    Executor,
    LocalExecutor,
    ScenarioBlock,
)
from tuner.gains import PAPER_EXPERIMENT_GAINS, gain_vector, parse_gains
from tuner.jobspec import parse_job
from tuner.objective import Objective
from tuner.search import Search
from tuner.simulate import prepare
from tuner.tune import tuning_scenarios

DURATIONS_MS = (1, 10, 100, 1000)


def gains_block(n: int, seed: int = 0) -> np.ndarray:
    """`n` gain columns near the paper's gains (distinct, all admissible)."""
    g0 = gain_vector("absmc", parse_gains("absmc", PAPER_EXPERIMENT_GAINS))
    rng = np.random.default_rng(seed)
    G = np.repeat(g0[:, None], n, axis=1)
    G[:9] *= rng.uniform(0.9, 1.1, (9, n))
    return G


def unit_seconds(block: ScenarioBlock) -> float:
    """Seconds of one rollout on one thread (median of 5 x 20)."""
    G = gains_block(20)
    m, i = block.models[0], block.inputs[0]
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        m.summaries(G, i, threads=1)
        times.append((time.perf_counter() - t0) / 20)
    return float(np.median(times))


def overhead_table(ex: DaskExecutor, block: ScenarioBlock, unit: float, rounds: int = 3) -> list[dict[str, Any]]:
    """Per tile duration: the same tiles on 2 local threads (one tile per thread at a time) and
    as Dask tasks; best of `rounds` paired rounds. Overhead per task = (Dask wall - local wall)
    x workers / tiles: what a task costs beyond running the same tile on a local thread."""
    rows = []
    for d_ms in DURATIONS_MS:
        per_tile = max(1, round(d_ms / 1000 / unit))
        tiles = max(4, min(200, round(4000 / d_ms)))  # ~4 s of work (200 tiles of 1 ms)
        G = gains_block(per_tile * tiles, seed=d_ms)
        parts = [G[:, k * per_tile : (k + 1) * per_tile] for k in range(tiles)]
        ex._unit_s, ex.tile_s, ex.min_remote_s = unit, per_tile * unit, 0.0
        walls_local, walls_dask = [], []
        tasks0 = ex.tasks
        for _ in range(rounds):
            t0 = time.perf_counter()
            with ThreadPoolExecutor(2) as pool:
                list(pool.map(block.models[0].summaries, parts, [block.inputs[0]] * tiles, [1] * tiles))
            walls_local.append(time.perf_counter() - t0)
            ex._unit_s = unit  # the same plan every round
            t0 = time.perf_counter()
            ex.run(SUMMARY_KERNEL, block, G)
            walls_dask.append(time.perf_counter() - t0)
        wl, wd = min(walls_local), min(walls_dask)
        rows.append({
            "tile_ms": d_ms, "measured_tile_ms": 1000 * wl * 2 / tiles, "rollouts_per_tile": per_tile,
            "tiles": (ex.tasks - tasks0) // rounds, "local_s": wl, "dask_s": wd,
            "overhead_ms": 1000 * (wd - wl) * ex.workers / tiles,
        })
    return rows


def fresh(obj: Objective, ex: Executor) -> Objective:
    o = copy.copy(obj)
    o.executor = ex
    o.simulations = o.rollouts = o.gradients = o.rejected = 0
    o.started = time.monotonic()
    return o


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=int, default=16000, help="simulations of the 200-scenario job")
    ap.add_argument("--draws", type=int, default=199, help="Monte-Carlo variations beside paper-30m")
    args = ap.parse_args()
    from distributed import LocalCluster

    prep = prepare("paper-30m")
    block = ScenarioBlock([prep])
    unit = unit_seconds(block)
    print(f"one rollout (paper-30m, one thread): {1000 * unit:.2f} ms")
    spec = parse_job({
        "name": "scale", "scenarios": ["paper-30m"], "aggregation": {"kind": "worst"},
        "variations": {"base": "paper-30m", "draws": args.draws, "seed": 99},
        "budget": {"max_simulations": args.budget, "max_wall_s": 36000},
        "strategy": {"local": "none", "batch_size": 16},
    })
    t0 = time.perf_counter()
    obj = Objective(spec.controller, tuning_scenarios(spec), spec.aggregation, spec.constraints)
    print(f"prepared {len(obj.scenarios)} scenarios in {time.perf_counter() - t0:.1f} s (driver, both runs)")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40) as cl:
        with DaskExecutor(cl.scheduler_address) as ex:
            ex.run(SUMMARY_KERNEL, block, gains_block(2))  # calibrate + load the model on the workers
            ex.min_remote_s = 0.0
            ex._unit_s = unit
            ex.run(SUMMARY_KERNEL, block, gains_block(8))
            rows = overhead_table(ex, block, unit)
            print("\n(1) per-task overhead, tiles of paper-30m rollouts, 2 local threads vs 2 Dask workers (best of 3 paired rounds)")
            print("| tile (nominal) | tile (measured) | rollouts/tile | tiles | local threads s | Dask s | overhead per task ms | local/Dask speed |")
            print("|---|---|---|---|---|---|---|---|")
            for r in rows:
                print(f"| {r['tile_ms']} ms | {r['measured_tile_ms']:.1f} ms | {r['rollouts_per_tile']} | {r['tiles']} | {r['local_s']:.3f} | "
                      f"{r['dask_s']:.3f} | {r['overhead_ms']:.2f} | {100 * r['local_s'] / r['dask_s']:.0f} % |")

        # (2) the 200-scenario robust job: defaults of the executor (tiles ~0.3 s, small calls local)
        res: dict[str, dict[str, Any]] = {}
        for name, make in (("local threads", LocalExecutor), ("dask 2 workers", lambda: DaskExecutor(cl.scheduler_address))):
            ex2 = make()
            o = fresh(obj, ex2)
            t0 = time.perf_counter()
            found = Search(spec, o).run()
            wall = time.perf_counter() - t0
            res[name] = {"wall_s": wall, "sims": o.simulations, "gains": found.best.gains, "info": ex2.info(),
                         "busy_s": getattr(ex2, "busy_s", 0.0), "remote_wall_s": getattr(ex2, "remote_wall_s", 0.0)}
            if isinstance(ex2, DaskExecutor):
                one = gains_block(1)
                calls = ex2.local_calls
                ex2.run(SUMMARY_KERNEL, block, one)
                res[name]["one_tile_local"] = ex2.local_calls == calls + 1
                res[name]["batches"] = ex2.remote_calls
            ex2.close()
    lo, da = res["local threads"], res["dask 2 workers"]
    print(f"\n(2) robust job, {len(obj.scenarios)} scenarios, worst case, {args.budget} simulations")
    print("| executor | search wall s | simulations | sims/s | tasks |")
    print("|---|---|---|---|---|")
    for name, r in res.items():
        print(f"| {name} | {r['wall_s']:.1f} | {r['sims']} | {r['sims'] / r['wall_s']:.0f} | {r['info']['tasks']} |")
    ratio = (da["sims"] / da["wall_s"]) / (lo["sims"] / lo["wall_s"])
    print(f"Dask / local simulations per second: {100 * ratio:.0f} % (target >= 85 %); same gains: {lo['gains'] == da['gains']}")
    print(f"one tile of 1 ms on the Dask executor ran in-process: {da['one_tile_local']}")

    # (3) projection from what the 2-worker run measured: the driver's own time (outside the
    # remote calls), the kernel seconds of the tiles, and the overhead per task
    info = da["info"]
    busy, remote, tasks, calls = da["busy_s"], da["remote_wall_s"], info["tasks"], max(1, info["remote_calls"])
    driver = da["wall_s"] - remote
    ovh = max(0.0, (remote * 2 - busy) / max(1, tasks))  # worker-seconds per task beyond its kernel work
    tiles_per_call = tasks / calls
    print("\n(3) PROJECTION (a model, not a measurement): search wall(W) = driver + (kernel work + overhead"
          " x tasks(W)) / W, tasks(W) = calls x max(tiles per call, W);"
          f" measured on 2 workers: driver {driver:.1f} s, kernel work {busy:.1f} s, {calls} remote calls,"
          f" {1000 * ovh:.1f} ms overhead per task")
    print("| workers | projected search wall s | projected sims/s | vs 2 local threads |")
    print("|---|---|---|---|")
    for w in (2, 16, 64):
        t = driver + (busy + ovh * calls * max(tiles_per_call, w)) / w
        print(f"| {w} | {t:.1f} | {da['sims'] / t:.0f} | {lo['wall_s'] / t:.1f}x |")


if __name__ == "__main__":
    main()
