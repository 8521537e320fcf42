"""Worker processes (``python -m jobs.cli worker``): signals, many processes, SIGKILL crashes."""

from __future__ import annotations

import signal
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from jobs.sqlstore import SqlJobStore
from jobs.store import JobState
from jobs.worker import prepare_optuna_storage
from tests.jobs.conftest import WorkerProcs, wait_for, wait_state

STOPPABLE = "tests.jobs.runners:stoppable_runner"
OPTUNA = "tests.jobs.runners:optuna_runner"
FAST = ("--heartbeat-seconds", "0.2", "--poll-seconds", "0.1")


def records(rec: Path, job_id: str, what: str) -> list[str]:
    """Executions of `job_id` that reached `what` (start/done)."""
    return [p.name.split(".")[1] for p in rec.glob(f"{job_id}.*.{what}")]


@pytest.fixture
def rec(tmp_path: Path) -> Path:
    d = tmp_path / "executions"
    d.mkdir()
    return d


def has_progress(store: SqlJobStore, job_id: str) -> Any:
    return store.get(job_id).progress.get("simulations")


# -- signals ----------------------------------------------------------------------------------------


def test_sigterm_requeues_the_running_job(
    store: SqlJobStore, worker_procs: WorkerProcs, rec: Path, tmp_path: Path
) -> None:
    release = tmp_path / "release"
    job, _ = store.submit({"duration": 60, "record_dir": str(rec), "release": str(release)})
    p = worker_procs.start("--lease-seconds", "10", *FAST, runner=STOPPABLE)
    wait_for(lambda: has_progress(store, job.id), timeout=30, what="the job to run")
    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0
    back = store.get(job.id)
    assert back.state is JobState.QUEUED and back.attempts == 0 and back.lease_token is None
    assert records(rec, job.id, "done") == []
    # not lost: the next worker picks it up and finishes it
    release.touch()
    p2 = worker_procs.start("--once", "--lease-seconds", "10", *FAST, runner=STOPPABLE)
    assert p2.wait(30) == 0
    done = store.get(job.id)
    assert done.state is JobState.SUCCEEDED and done.attempts == 1
    assert len(records(rec, job.id, "start")) == 2
    assert records(rec, job.id, "done") == [done.result["execution"]]  # type: ignore[index]


def test_sigterm_lets_a_finishing_job_finish(
    store: SqlJobStore, worker_procs: WorkerProcs, rec: Path
) -> None:
    job, _ = store.submit({"duration": 1.5, "ignore_stop": True, "record_dir": str(rec)})
    p = worker_procs.start("--lease-seconds", "10", *FAST, runner=STOPPABLE)
    wait_for(lambda: has_progress(store, job.id), timeout=30, what="the job to run")
    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 0
    assert store.get(job.id).state is JobState.SUCCEEDED
    assert len(records(rec, job.id, "done")) == 1


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_signal_drains_every_worker_process(
    store: SqlJobStore, worker_procs: WorkerProcs, rec: Path, signum: signal.Signals
) -> None:
    ids = [store.submit({"duration": 60, "record_dir": str(rec)})[0].id for _ in range(3)]
    parent = worker_procs.start(
        "--concurrency", "2", "--lease-seconds", "10", *FAST, runner=STOPPABLE
    )
    wait_for(lambda: store.counts()["running"] == 2, timeout=30, what="two running jobs")
    wait_for(lambda: all(has_progress(store, i) for i in ids[:2]), timeout=10)
    parent.send_signal(signum)
    assert parent.wait(15) == 0
    assert store.counts() == {
        "queued": 3,
        "running": 0,
        "succeeded": 0,
        "failed": 0,
        "cancelled": 0,
    }
    assert all(store.get(i).attempts == 0 for i in ids)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False


def test_worker_processes_drain_when_their_parent_dies(
    store: SqlJobStore, worker_procs: WorkerProcs, rec: Path
) -> None:
    ids = [store.submit({"duration": 60, "record_dir": str(rec)})[0].id for _ in range(2)]
    parent = worker_procs.start(
        "--concurrency", "2", "--lease-seconds", "30", *FAST, runner=STOPPABLE
    )
    wait_for(lambda: all(has_progress(store, i) for i in ids), timeout=30, what="two jobs")
    children = [
        int(pid)
        for pid in Path(f"/proc/{parent.pid}/task/{parent.pid}/children").read_text().split()
    ]
    assert len(children) == 2
    parent.kill()
    parent.wait()
    wait_for(lambda: store.counts()["queued"] == 2, timeout=10, what="both jobs requeued")
    wait_for(lambda: not any(_alive(pid) for pid in children), timeout=10, what="children to exit")


def test_cancel_of_a_running_job_in_a_worker_process(
    store: SqlJobStore, worker_procs: WorkerProcs, rec: Path
) -> None:
    job, _ = store.submit({"duration": 60, "record_dir": str(rec)})
    nxt, _ = store.submit({"duration": 0.1, "record_dir": str(rec)})
    worker_procs.start("--lease-seconds", "30", runner=STOPPABLE)  # default 1 s heartbeat
    wait_for(lambda: has_progress(store, job.id), timeout=30, what="the job to run")
    t0 = time.monotonic()
    store.request_cancel(job.id)
    wait_state(store, job.id, JobState.CANCELLED, timeout=6)
    assert time.monotonic() - t0 < 5.0
    wait_state(store, nxt.id, JobState.SUCCEEDED)  # the worker goes on with the next job


@pytest.mark.parametrize(
    ("url", "args", "code"),
    [
        ("sqlite:///{tmp}/j.db", ["--lease-seconds", "1", "--heartbeat-seconds", "2"], 2),
        ("sqlite:///{tmp}/j.db", ["--once", "--runner", "no.such:runner"], 2),
        ("mysql://root@127.0.0.1/x", ["--once"], 2),
        ("postgresql://postgres@127.0.0.1:1/nope", ["--once"], 1),
    ],
    ids=["heartbeat-too-long", "bad-runner", "unsupported-db", "unreachable-db"],
)
def test_cli_errors(tmp_path: Path, url: str, args: list[str], code: int) -> None:
    procs = WorkerProcs(url.format(tmp=tmp_path), tmp_path)
    p = procs.start(*args)
    try:
        assert p.wait(30) == code, procs.logs()
    finally:
        procs.stop_all()


# -- many processes -----------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_every_job_runs_exactly_once(
    db_url: str, store: SqlJobStore, worker_procs: WorkerProcs, rec: Path
) -> None:
    """200 short jobs over 8 worker processes (PostgreSQL) or 4 (SQLite), half of them
    submitted while the workers already run: each job executes exactly once."""
    n_procs = 8 if db_url.startswith("postgresql") else 4
    n_jobs = 200

    def submit(lo: int, hi: int) -> list[str]:
        return [
            store.submit({"n": i, "sleep": 0.002, "record_dir": str(rec)})[0].id
            for i in range(lo, hi)
        ]

    ids = submit(0, n_jobs // 2)
    parent = worker_procs.start(
        "--concurrency",
        str(n_procs),
        "--lease-seconds",
        "30",
        "--heartbeat-seconds",
        "0.5",
        "--poll-seconds",
        "0.05",
    )
    wait_for(lambda: store.counts()["succeeded"] > 0, timeout=60, what="a first job")
    ids += submit(n_jobs // 2, n_jobs)
    wait_for(lambda: store.counts()["succeeded"] == n_jobs, timeout=120, what="all jobs")
    parent.send_signal(signal.SIGTERM)
    assert parent.wait(30) == 0

    assert store.counts()["succeeded"] == n_jobs
    pids: Counter[int] = Counter()
    for n, job_id in enumerate(ids):
        job = store.get(job_id)
        assert job.state is JobState.SUCCEEDED and job.attempts == 1
        assert job.result is not None and job.result["n"] == n
        assert records(rec, job_id, "start") == [job.result["execution"]]
        assert records(rec, job_id, "done") == [job.result["execution"]]
        pids[job.result["pid"]] += 1
    assert len(list(rec.iterdir())) == 2 * n_jobs
    assert len(pids) >= 2, f"only one process did work: {pids}"


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize(
    "kills_wanted", [pytest.param(20, marks=pytest.mark.acceptance), 8], ids=lambda n: f"{n}-kills"
)
def test_sigkilled_workers_lose_no_job(
    db_url: str, store: SqlJobStore, worker_procs: WorkerProcs, rec: Path, kills_wanted: int
) -> None:
    """`kills_wanted` times in a row, SIGKILL a worker process in the middle of an Optuna job:
    every job still ends with exactly one result, and its study keeps the trials of the killed
    attempts. Default run: 8 kills over the 6 jobs (each kill costs a worker start and a lease
    expiry: ~2.5 s); `-m acceptance`: 20 kills, the full-size check."""
    import optuna

    n_jobs, trials = 6, 16
    prepare_optuna_storage(db_url)
    spec = {"trials": trials, "sleep": 0.08, "record_dir": str(rec)}
    ids = [store.submit(spec, max_attempts=100)[0].id for _ in range(n_jobs)]
    args = ("--lease-seconds", "2", *FAST)
    alive = {p.pid: p for p in (worker_procs.start(*args, runner=OPTUNA) for _ in range(3))}

    killed: list[tuple[str, str]] = []  # (job id, execution)
    deadline = time.monotonic() + 120
    while len(killed) < kills_wanted:
        assert time.monotonic() < deadline, f"only {len(killed)} kills"
        victim = None
        for job in store.list(state=JobState.RUNNING)[0]:
            prog = job.progress
            if (
                prog.get("attempt_trials", 0) >= 1  # mid-job: this attempt has finished trials
                and prog.get("pid") in alive
                and (job.id, prog.get("execution")) not in killed
            ):
                victim = job
                break
        if victim is None:
            assert store.counts()["succeeded"] < n_jobs, (
                f"ran out of jobs after {len(killed)} kills"
            )
            time.sleep(0.03)
            continue
        proc = alive.pop(victim.progress["pid"])
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        killed.append((victim.id, victim.progress["execution"]))
        new = worker_procs.start(*args, runner=OPTUNA)
        alive[new.pid] = new

    wait_for(lambda: store.counts()["succeeded"] == n_jobs, timeout=90, what="all jobs")
    for p in alive.values():
        p.send_signal(signal.SIGTERM)
    assert all(p.wait(15) == 0 for p in alive.values())

    kills = Counter(job_id for job_id, _ in killed)
    print("kills per job:", sorted(kills.values()))
    assert len(kills) >= 2, "the kills should hit several jobs"
    for job_id in ids:
        job = store.get(job_id)
        assert job.state is JobState.SUCCEEDED and job.result is not None
        assert job.attempts == kills[job_id] + 1  # one claim per killed attempt, plus the last
        assert records(rec, job_id, "done") == [job.result["execution"]]  # exactly one result
        assert len(records(rec, job_id, "start")) == job.attempts
        study = optuna.load_study(study_name=f"job-{job_id}", storage=db_url)
        complete = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,))
        assert len(complete) == trials  # continued, not restarted: no extra trials
        executions = {t.user_attrs["execution"] for t in complete}
        for killed_job, execution in killed:
            if killed_job == job_id:
                assert execution in executions, "a killed attempt's trials are missing"
        assert job.result["trials"] == trials
