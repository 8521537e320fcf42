"""The worker dispatches by job kind: tuning jobs to the tuning runner, calibration jobs to the
calibration runner with their inputs (`ctx.inputs`); the calibration runner turns a stop request
into `JobStopped`, so a cancelled calibration ends cancelled."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from jobs.calibration import run_calibration_job
from jobs.sqlstore import SqlJobStore
from jobs.store import CALIBRATION_KIND, JobState
from jobs.worker import Worker
from tests.jobs.conftest import wait_state
from tuner.service import JobContext, JobStopped

ROOT = Path(__file__).resolve().parents[2]


def short_run(name: str, rows: int) -> str:
    lines = (ROOT / "examples" / "recordings" / name).read_text().splitlines()
    return "\n".join(lines[: rows + 1]) + "\n"


@pytest.fixture
def worker_of(store: SqlJobStore) -> Iterator[Any]:
    started: list[tuple[Worker, threading.Thread]] = []

    def start(**kw: Any) -> Worker:
        w = Worker(store, heartbeat_s=0.1, poll_s=0.05, lease_s=5.0, **kw)
        t = threading.Thread(target=w.run_forever, daemon=True)
        t.start()
        started.append((w, t))
        return w

    yield start
    for w, t in started:
        w.stop(drain=True)
        t.join(15)


def test_jobs_go_to_the_runner_of_their_kind(store: SqlJobStore, worker_of: Any) -> None:
    def tuning(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
        return {"ran": "tuning", "spec": spec}

    def calibration(spec: dict[str, Any], ctx: Any) -> dict[str, Any]:
        ctx.progress(7, 0.5, phase="fitting")
        return {"ran": "calibration", "spec": spec, "inputs": ctx.inputs, "kind": ctx.kind}

    inputs = {"runs": {"a.csv": "t_s\n0\n"}}
    cal, _ = store.submit({"runs": ["a.csv"]}, kind=CALIBRATION_KIND, inputs=inputs)
    tun, _ = store.submit({"n": 1})
    worker_of(runner=tuning, runners={CALIBRATION_KIND: calibration})
    done = wait_state(store, cal.id, JobState.SUCCEEDED)
    assert done.result == {"ran": "calibration", "spec": {"runs": ["a.csv"]}, "inputs": inputs,
                           "kind": CALIBRATION_KIND}  # fmt: skip
    assert done.progress == {"simulations": 7, "best_objective": 0.5, "phase": "fitting"}
    assert wait_state(store, tun.id, JobState.SUCCEEDED).result == {
        "ran": "tuning",
        "spec": {"n": 1},
    }


class Ctx:
    """A `JobContext` with inputs, as the worker builds it (`jobs.worker.RunContext`)."""

    def __init__(self, inputs: dict[str, Any], stop: bool) -> None:
        self.inputs = inputs
        self.stop = stop
        self.seen: list[tuple[int, float | None, dict[str, Any]]] = []

    def progress(self, simulations: int, best_objective: float | None, **extra: Any) -> None:
        self.seen.append((simulations, best_objective, extra))

    def should_stop(self) -> bool:
        return self.stop


SPEC = {"base": "paper-30m", "runs": ["a.csv"],
        "parameters": {"truth_factors.bulk_modulus": {"low": 0.4, "high": 2.0}},
        "starts": 1, "max_evaluations": 10}  # fmt: skip


def test_the_calibration_runner_fits_reports_progress_and_stops() -> None:
    inputs = {"runs": {"a.csv": short_run("fit-a.csv", 200)}}
    ctx = Ctx(inputs, stop=False)
    doc = run_calibration_job(SPEC, ctx)
    assert doc["schema"] == "calibration/v1" and "truth_factors.bulk_modulus" in doc["parameters"]
    assert ctx.seen and ctx.seen[-1][2] == {"phase": "done"}
    with pytest.raises(JobStopped):
        run_calibration_job(SPEC, Ctx(inputs, stop=True))
    with pytest.raises(ValueError, match="needs its runs"):
        run_calibration_job(SPEC, Ctx({}, stop=False))
