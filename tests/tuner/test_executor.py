"""The evaluation seam on a real Dask cluster (processes, so pickling bugs show): the same bits
as local threads for any worker count and tile size, the compiled model built once per worker,
a worker killed mid-job, small calls kept local, an unreachable scheduler named."""

from __future__ import annotations

import os
import signal
import socket
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from models.errors import InvalidInput
from tuner.executor import DaskExecutor, LocalExecutor, ScenarioBlock, tile_plan, worker_stats
from tuner.gains import PAPER_EXPERIMENT_GAINS, gain_vector, parse_gains
from tuner.jobspec import parse_job
from tuner.objective import Objective
from tuner.tune import run_tuning, tuning_scenarios

distributed = pytest.importorskip("distributed")


def robust_job(budget: int = 360, **kw: Any) -> Any:
    doc = {
        "name": "dask", "scenarios": ["paper-30m", "paper-50m"],
        "variations": {"base": "paper-30m", "draws": 2, "seed": 5},
        "aggregation": {"kind": "worst"}, "constraints": {"u_tv_max": 0.3},
        "validation": {"monte_carlo": {"base": "paper-30m", "draws": 3, "seed": 9}},
        "budget": {"max_simulations": budget, "max_wall_s": 3600},
        "strategy": {"local_fraction": 0.3, "batch_size": 8},
    }
    return parse_job(doc | kw)


@pytest.fixture(scope="module")
def cluster() -> Iterator[Any]:
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=40
    ) as c:
        yield c


@pytest.fixture(scope="module")
def local_doc() -> dict[str, Any]:
    return run_tuning(robust_job())


def same_result(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a["gains"] == b["gains"]
    assert a["metrics"] == b["metrics"]
    assert a["validation"]["scenarios"] == b["validation"]["scenarios"]
    assert a["history"] == b["history"]
    assert a["search"]["simulations"] == b["search"]["simulations"]


def test_tile_plan_covers_every_pair_once() -> None:
    for B, n, unit, workers in [(16, 20, 1e-3, 2), (1, 200, 5e-3, 16), (64, 1, 1e-3, 4), (3, 3, 1.0, 64)]:
        plan = tile_plan(B, n, unit, 0.1, workers)
        pairs = [(b, s) for cand, sc in plan for b in cand for s in sc]
        assert sorted(pairs) == [(b, s) for b in range(B) for s in range(n)]
        assert len(plan) >= min(workers, B * n)


@pytest.mark.parametrize("tile_s", [0.01, 1.0])
def test_dask_gives_the_local_bits_on_two_workers(cluster: Any, local_doc: dict[str, Any], tile_s: float) -> None:
    with DaskExecutor(cluster.scheduler_address, tile_s=tile_s, min_remote_s=0.0) as ex:
        doc = run_tuning(robust_job(), executor=ex)
    same_result(local_doc, doc)
    info = doc["search"]["executor"]
    assert info["kind"] == "dask" and info["workers"] == 2 and info["tasks"] > 0
    assert info["address"] == cluster.scheduler_address
    assert local_doc["search"]["executor"]["kind"] == "local"


def test_one_worker_and_the_models_built_once_per_worker(cluster: Any, local_doc: dict[str, Any]) -> None:
    with DaskExecutor(cluster.scheduler_address, tile_s=0.05, min_remote_s=0.0) as ex:
        one = sorted(ex.client.scheduler_info()["workers"])[:1]
        ex.restrict = one
        ex.workers = 1
        doc = run_tuning(robust_job(), executor=ex)
        stats = ex.client.run(worker_stats)
    same_result(local_doc, doc)
    assert doc["search"]["executor"]["workers"] == 1
    keys = {p.model.key for p in Objective("absmc", tuning_scenarios(robust_job())).preps}
    # every worker that ran a tile built each model it needed once (the earlier tests ran the
    # same structures on both workers: still once)
    assert all(s["models_loaded"] <= len(keys) for s in stats.values()), stats
    assert stats[one[0]]["models_loaded"] == len(keys) and stats[one[0]]["tiles"] > 0


def test_small_calls_stay_in_process(cluster: Any) -> None:
    spec = robust_job()
    obj = Objective("absmc", tuning_scenarios(spec)[:1])
    g = gain_vector("absmc", parse_gains("absmc", PAPER_EXPERIMENT_GAINS))[:, None]
    with DaskExecutor(cluster.scheduler_address) as ex:
        first = ex.summaries(obj.block, g)  # calibrates the cost model, in-process
        again = ex.summaries(obj.block, g)  # one 1-2 ms tile: stays local
        assert ex.tasks == 0 and ex.local_calls == 2
        assert "in-process" in ex.info()["note"]
    assert np.array_equal(first, again)
    assert np.array_equal(first, LocalExecutor().summaries(ScenarioBlock(obj.preps), g))


def test_a_worker_killed_mid_job_leaves_the_result_unchanged(cluster: Any, local_doc: dict[str, Any]) -> None:
    # the kill is tied to the job's progress, not to the clock: it lands while the second remote
    # call's tiles are in flight (how many tiles a call makes depends on the measured speed, so a
    # task-count threshold could be reached only by the last call)
    with DaskExecutor(cluster.scheduler_address, tile_s=0.02, min_remote_s=0.0) as ex:
        pids = ex.client.run(os.getpid)
        victim = sorted(pids)[0]
        gather = ex._gather
        calls = 0

        def gather_killing_a_worker_on_the_second_call(tasks: list[Any]) -> list[Any]:
            nonlocal calls
            calls += 1
            if calls == 2:
                os.kill(pids[victim], signal.SIGKILL)
            return gather(tasks)

        ex._gather = gather_killing_a_worker_on_the_second_call  # type: ignore[method-assign]
        doc = run_tuning(robust_job(), executor=ex)
    same_result(local_doc, doc)
    assert calls > 2  # the job went on on the cluster after the kill


def test_unreachable_scheduler_is_named() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    with pytest.raises(InvalidInput) as err:
        DaskExecutor(address, timeout_s=1.0)
    assert err.value.field == "--dask" and address in str(err.value)
