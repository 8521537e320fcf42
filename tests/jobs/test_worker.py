"""The worker in this process (threads): outcomes, progress, cancel, drain and lease loss."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from jobs.connect import open_store
from jobs.errors import StoreUnavailable
from jobs.sqlstore import SqlJobStore
from jobs.store import JobState
from jobs.worker import Worker, jsonable, load_runner
from models.errors import InvalidInput
from tests.jobs.conftest import FakeClock, wait_for, wait_state
from tuner.service import JobContext, JobStopped

Runner = Callable[[dict[str, Any], JobContext], dict[str, Any]]


class Workers:
    """Workers running `run_forever` in background threads; all drained at teardown."""

    def __init__(self, store: SqlJobStore) -> None:
        self.store = store
        self.running: list[tuple[Worker, threading.Thread]] = []

    def start(self, runner: Runner, **kw: Any) -> Worker:
        kw = {"heartbeat_s": 0.1, "poll_s": 0.05, "lease_s": 5.0, **kw}
        w = Worker(kw.pop("store", self.store), runner, **kw)
        t = threading.Thread(target=w.run_forever, daemon=True)
        t.start()
        self.running.append((w, t))
        return w

    def stop_all(self) -> None:
        for w, _ in self.running:
            w.stop(drain=True)
        for _, t in self.running:
            t.join(15)
            assert not t.is_alive(), "a worker did not stop"


@pytest.fixture
def workers(store: SqlJobStore) -> Iterator[Workers]:
    ws = Workers(store)
    yield ws
    ws.stop_all()


def until_stopped(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    """Reports progress every 20 ms until told to stop."""
    i = 0
    while not ctx.should_stop():
        i += 1
        ctx.progress(i, 1.0 / i)
        time.sleep(0.02)
    raise JobStopped("asked to stop")


# -- outcomes -------------------------------------------------------------------------------------------


def test_result_is_stored_and_ctx_is_filled(store: SqlJobStore, workers: Workers) -> None:
    seen: dict[str, Any] = {}

    def runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        seen.update(spec=spec, study=ctx.study_name, storage=ctx.optuna_storage)
        ctx.progress(3, 0.5, phase="done")
        return {"gains": [1.0, 2.0], "best": 0.5}

    job, _ = store.submit({"scenario": "a"})
    workers.start(runner)
    done = wait_state(store, job.id, JobState.SUCCEEDED)
    assert done.result == {"gains": [1.0, 2.0], "best": 0.5}
    assert done.progress == {"simulations": 3, "best_objective": 0.5, "phase": "done"}
    assert done.attempts == 1 and done.error is None
    assert seen == {
        "spec": {"scenario": "a"},
        "study": f"job-{job.id}",
        "storage": store.optuna_storage_url,
    }
    if store.backend == "postgresql":
        assert store.optuna_storage_url == store.url
    else:
        assert store.optuna_storage_url == store.url + "?timeout=30.0"


def test_runner_exception_fails_the_job(store: SqlJobStore, workers: Workers) -> None:
    def runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        raise InvalidInput("scenarios.0.load", "negative force")

    job, _ = store.submit({})
    workers.start(runner)
    failed = wait_state(store, job.id, JobState.FAILED)
    assert failed.error == "InvalidInput: scenarios.0.load: negative force"
    assert failed.attempts == 1


def test_jobs_run_in_order_one_at_a_time(store: SqlJobStore, workers: Workers) -> None:
    order: list[int] = []

    def runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        order.append(spec["n"])
        return {"n": spec["n"]}

    ids = [store.submit({"n": i})[0].id for i in range(5)]
    workers.start(runner)
    for job_id in ids:
        wait_state(store, job_id, JobState.SUCCEEDED)
    assert order == list(range(5))


@pytest.mark.parametrize(
    ("returned", "error"),
    [(None, "invalid result: the runner returned NoneType"), ({"x": object()}, "invalid result")],
)
def test_invalid_results_fail_the_job(
    store: SqlJobStore, workers: Workers, returned: Any, error: str
) -> None:
    job, _ = store.submit({})
    workers.start(lambda spec, ctx: returned)
    failed = wait_state(store, job.id, JobState.FAILED)
    assert failed.error is not None and failed.error.startswith(error)


def test_non_finite_numbers_become_null(store: SqlJobStore, workers: Workers) -> None:
    job, _ = store.submit({})
    workers.start(lambda spec, ctx: {"objective": math.inf, "t": (1, math.nan)})
    assert wait_state(store, job.id, JobState.SUCCEEDED).result == {
        "objective": None,
        "t": [1, None],
    }


def test_default_runner_is_the_tuner(store: SqlJobStore) -> None:
    from tuner.service import run_job

    worker = Worker(store, lease_s=5, heartbeat_s=0.1)
    assert worker.runner is run_job
    assert load_runner("tuner.service:run_job") is run_job
    assert load_runner("tuner.service.run_job") is run_job
    for bad in ("nope", "no.such.module:f", "tuner.service:missing"):
        with pytest.raises(InvalidInput):
            load_runner(bad)


def test_worker_rejects_a_heartbeat_longer_than_the_lease(store: SqlJobStore) -> None:
    with pytest.raises(InvalidInput) as e:
        Worker(store, until_stopped, lease_s=1, heartbeat_s=1)
    assert e.value.field == "heartbeat_s"


def test_jsonable() -> None:
    class Scalar:
        def tolist(self) -> float:
            return 2.5

    assert jsonable({1: (Scalar(), -math.inf), "s": {"x"}}) == {"1": [2.5, None], "s": "{'x'}"}
    with pytest.raises(TypeError):
        jsonable({"s": {"x"}}, strict=True)


# -- progress, cancel, drain ------------------------------------------------------------------------------


def test_progress_reaches_the_store_within_a_heartbeat(
    store: SqlJobStore, workers: Workers
) -> None:
    release = threading.Event()
    step = {"n": 0}

    def runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        while not release.is_set():
            ctx.progress(step["n"], None, stage="sim")
            time.sleep(0.01)
        return {}

    job, _ = store.submit({})
    workers.start(runner, heartbeat_s=1.0)
    for n in (5, 17):
        step["n"] = n
        t0 = time.monotonic()
        wait_for(lambda: store.get(job.id).progress.get("simulations") == step["n"], timeout=3)
        assert time.monotonic() - t0 < 2.0
    release.set()
    wait_state(store, job.id, JobState.SUCCEEDED)


def test_cancel_of_a_running_job_within_5s(store: SqlJobStore, workers: Workers) -> None:
    job, _ = store.submit({})
    workers.start(until_stopped, heartbeat_s=1.0, lease_s=30)  # the production heartbeat
    wait_for(lambda: store.get(job.id).progress.get("simulations"), what="progress")
    t0 = time.monotonic()
    store.request_cancel(job.id)
    cancelled = wait_state(store, job.id, JobState.CANCELLED, timeout=6)
    assert time.monotonic() - t0 < 5.0
    assert cancelled.result is None and cancelled.error is None


def test_cancel_of_a_runner_that_ignores_it(store: SqlJobStore, workers: Workers) -> None:
    """A runner that never looks at should_stop() is abandoned; its late result is discarded."""
    release = threading.Event()
    finished = threading.Event()

    def stubborn(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        release.wait(30)
        finished.set()
        return {"late": True}

    job, _ = store.submit({})
    workers.start(stubborn, heartbeat_s=1.0, lease_s=30)
    wait_state(store, job.id, JobState.RUNNING)
    t0 = time.monotonic()
    store.request_cancel(job.id)
    wait_state(store, job.id, JobState.CANCELLED, timeout=6)
    assert time.monotonic() - t0 < 5.0
    release.set()
    finished.wait(5)
    time.sleep(0.2)
    final = store.get(job.id)
    assert final.state is JobState.CANCELLED and final.result is None


def test_drain_requeues_the_running_job(store: SqlJobStore, workers: Workers) -> None:
    job, _ = store.submit({})
    w = workers.start(until_stopped)
    wait_for(lambda: store.get(job.id).progress.get("simulations"), what="progress")
    w.stop(drain=True)
    back = wait_state(store, job.id, JobState.QUEUED)
    assert back.attempts == 0 and back.lease_token is None
    assert back.progress["simulations"] > 0  # the progress so far is kept
    again = store.claim("other", 5)
    assert again is not None and again.id == job.id


def test_drain_lets_a_finishing_job_finish(store: SqlJobStore, workers: Workers) -> None:
    def finishes_soon(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        while not ctx.should_stop():
            time.sleep(0.01)
        time.sleep(0.3)  # wraps up instead of raising JobStopped
        return {"finished": True}

    job, _ = store.submit({})
    w = workers.start(finishes_soon)
    wait_state(store, job.id, JobState.RUNNING)
    w.stop(drain=True)
    assert wait_state(store, job.id, JobState.SUCCEEDED).result == {"finished": True}


def test_drain_gives_up_on_a_stubborn_runner(store: SqlJobStore, workers: Workers) -> None:
    release = threading.Event()

    def stubborn(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        release.wait(30)
        return {}

    job, _ = store.submit({})
    w = workers.start(stubborn, drain_grace_s=0.5)
    wait_state(store, job.id, JobState.RUNNING)
    w.stop(drain=True)
    wait_state(store, job.id, JobState.QUEUED, timeout=3)
    release.set()


def test_stop_without_drain_finishes_the_job(store: SqlJobStore, workers: Workers) -> None:
    started = threading.Event()

    def runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        started.set()
        time.sleep(0.5)
        return {"stopped_early": ctx.should_stop()}

    first, _ = store.submit({})
    second, _ = store.submit({})
    w = workers.start(runner)
    started.wait(5)
    w.stop(drain=False)
    assert wait_state(store, first.id, JobState.SUCCEEDED).result == {"stopped_early": False}
    time.sleep(0.3)
    assert store.get(second.id).state is JobState.QUEUED


def test_job_stopped_without_a_request_fails(store: SqlJobStore, workers: Workers) -> None:
    def runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        raise JobStopped("why?")

    job, _ = store.submit({})
    workers.start(runner)
    assert wait_state(store, job.id, JobState.FAILED).error == "JobStopped: why?"


def test_a_lost_lease_stops_the_runner_and_writes_nothing(
    store: SqlJobStore, workers: Workers, db_url: str
) -> None:
    stopped = threading.Event()

    def runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        while not ctx.should_stop():
            time.sleep(0.01)
        stopped.set()
        return {"from": "the old holder"}  # discarded: the lease is gone

    job, _ = store.submit({})
    workers.start(runner, heartbeat_s=0.2, lease_s=5)
    wait_state(store, job.id, JobState.RUNNING)
    later = FakeClock()
    later.advance(60)
    thief_store = open_store(db_url, clock=later)
    try:
        thief = thief_store.claim("thief", 600)  # rescues the "expired" lease and takes the job
        assert thief is not None and thief.id == job.id
        assert stopped.wait(3), "the runner was not told to stop"
        time.sleep(0.3)
        assert store.get(job.id).result is None
        assert thief_store.complete(job.id, thief.lease_token or "", {"from": "the thief"})
    finally:
        thief_store.close()
    assert store.get(job.id).result == {"from": "the thief"}


class FlakyStore:
    """Delegates to a store, but the first `fail_n` calls of the named methods raise."""

    def __init__(self, inner: SqlJobStore, methods: set[str], fail_n: int) -> None:
        self._inner = inner
        self._methods = methods
        self.left = fail_n
        self.url = inner.url

    def __getattr__(self, name: str) -> Any:
        fn = getattr(self._inner, name)
        if name not in self._methods:
            return fn

        def flaky(*a: Any, **kw: Any) -> Any:
            if self.left > 0:
                self.left -= 1
                raise StoreUnavailable("flaky")
            return fn(*a, **kw)

        return flaky


def test_survives_an_unavailable_store(store: SqlJobStore, workers: Workers) -> None:
    flaky = FlakyStore(store, {"claim", "heartbeat", "complete"}, fail_n=3)

    def runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        time.sleep(0.5)
        return {"ok": True}

    job, _ = store.submit({})
    workers.start(runner, store=flaky)
    assert wait_state(store, job.id, JobState.SUCCEEDED).result == {"ok": True}


def test_run_once(store: SqlJobStore) -> None:
    w = Worker(store, lambda spec, ctx: {"n": spec["n"]}, lease_s=5, heartbeat_s=0.1)
    assert not w.run_once()
    job, _ = store.submit({"n": 1})
    assert w.run_once()
    assert store.get(job.id).result == {"n": 1}
    w.stop()
    store.submit({"n": 2})
    assert not w.run_once()  # stopped: claims nothing


def test_run_forever_returns_promptly_on_stop(store: SqlJobStore) -> None:
    w = Worker(store, until_stopped, lease_s=5, heartbeat_s=0.1, poll_s=10)
    t = threading.Thread(target=w.run_forever)
    t.start()
    time.sleep(0.2)
    t0 = time.monotonic()
    w.stop()
    t.join(5)
    assert not t.is_alive() and time.monotonic() - t0 < 1.0


# -- the Dask executor (issue 10) ------------------------------------------------------------------


def test_a_lost_cluster_requeues_the_job(store: SqlJobStore, workers: Workers) -> None:
    """The scheduler lost mid-job (`ExecutorLost`): the attempt ends and the queue runs it again."""
    from tuner.executor import ExecutorLost

    calls: list[str | None] = []

    def runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        calls.append(getattr(ctx, "dask_address", None))
        if len(calls) == 1:
            raise ExecutorLost("lost the Dask scheduler at tcp://10.0.0.9:8786: connection closed")
        return {"ok": True}

    job, _ = store.submit({})
    workers.start(runner, dask_address="tcp://10.0.0.9:8786")
    done = wait_state(store, job.id, JobState.SUCCEEDED)
    assert done.result == {"ok": True} and calls == ["tcp://10.0.0.9:8786"] * 2


DASK_JOB = {
    "name": "dask-service", "scenarios": ["paper-30m", "paper-50m"],
    "variations": {"base": "paper-30m", "draws": 6, "seed": 3},
    "aggregation": {"kind": "worst"}, "budget": {"max_simulations": 1000, "max_wall_s": 600},
    "strategy": {"local": "none", "batch_size": 64},
}
"""Batches of 64 candidates on 8 scenarios (~0.1-0.3 s of rollouts each): past the executor's
`DEFAULT_MIN_REMOTE_S` (0.05 s) on any machine, so they go to the cluster. With 16 candidates on
4 scenarios a fast machine kept every call in-process (`tasks` 0) and the test failed."""


@pytest.fixture
def sqlite_store(tmp_path: Any) -> Iterator[SqlJobStore]:
    s = open_store(f"sqlite:///{tmp_path}/jobs.db")
    assert isinstance(s, SqlJobStore)
    yield s
    s.close()


def test_service_with_a_dask_address_runs_the_job_on_the_cluster(
    sqlite_store: SqlJobStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0", silence_logs=40
    ) as cluster:
        monkeypatch.setenv("TUNER_DASK_ADDRESS", cluster.scheduler_address)
        job, _ = sqlite_store.submit(DASK_JOB)
        ws = Workers(sqlite_store)
        ws.start(load_runner("tuner.service:run_job"))  # the service's embedded worker
        try:
            done = wait_state(sqlite_store, job.id, JobState.SUCCEEDED, JobState.FAILED, timeout=240)
        finally:
            ws.stop_all()
    assert done.state == JobState.SUCCEEDED, done.error
    executor = done.result["search"]["executor"]
    assert executor["kind"] == "dask" and executor["address"] == cluster.scheduler_address
    assert executor["workers"] == 2 and executor["tasks"] > 0


def test_service_with_a_dead_scheduler_fails_naming_it(
    sqlite_store: SqlJobStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    monkeypatch.setenv("TUNER_DASK_ADDRESS", address)
    monkeypatch.setenv("TUNER_DASK_CONNECT_TIMEOUT_S", "1")
    job, _ = sqlite_store.submit(DASK_JOB)
    ws = Workers(sqlite_store)
    ws.start(load_runner("tuner.service:run_job"))
    try:
        failed = wait_state(sqlite_store, job.id, JobState.FAILED, JobState.SUCCEEDED, timeout=60)
    finally:
        ws.stop_all()
    assert failed.state == JobState.FAILED
    assert failed.error is not None and address in failed.error and "TUNER_DASK_ADDRESS" in failed.error
    assert failed.attempts == 1


def test_worker_processes_get_the_dask_address() -> None:
    from jobs.worker import WorkerOptions

    argv = WorkerOptions(database_url="sqlite://", dask_address="tcp://10.0.0.9:8786").child_argv()
    assert argv[argv.index("--dask") + 1] == "tcp://10.0.0.9:8786"
    assert "--dask" not in WorkerOptions(database_url="sqlite://").child_argv()
