"""Job runners for the worker-process tests (``--runner tests.jobs.runners:NAME``).

Each execution leaves files in ``spec["record_dir"]`` so a test can prove exactly-once runs:
``<job_id>.<execution>.start`` when it starts and ``<job_id>.<execution>.done`` just before
it returns a result.
"""

from __future__ import annotations

import os
import time
import uuid
from pathlib import Path
from typing import Any

from tuner.service import JobContext, JobStopped


def _job_id(ctx: JobContext) -> str:
    return ctx.study_name.removeprefix("job-")


def _mark(spec: dict[str, Any], ctx: JobContext, execution: str, what: str) -> None:
    if "record_dir" in spec:
        path = Path(spec["record_dir"]) / f"{_job_id(ctx)}.{execution}.{what}"
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)


def record_runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    """A short job: sleeps ``spec["sleep"]`` seconds and records its execution."""
    execution = uuid.uuid4().hex
    _mark(spec, ctx, execution, "start")
    time.sleep(float(spec.get("sleep", 0.0)))
    ctx.progress(1, 0.0)
    _mark(spec, ctx, execution, "done")
    return {"n": spec.get("n"), "execution": execution, "pid": os.getpid()}


def stoppable_runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    """Ticks every 50 ms (reporting progress) for ``spec["duration"]`` seconds; returns early
    when the file ``spec["release"]`` exists. Raises JobStopped on ``should_stop()`` unless
    ``spec["ignore_stop"]``."""
    execution = uuid.uuid4().hex
    _mark(spec, ctx, execution, "start")
    deadline = time.monotonic() + float(spec.get("duration", 60.0))
    release = spec.get("release")
    ticks = 0
    while time.monotonic() < deadline:
        if release and os.path.exists(release):
            break
        if ctx.should_stop() and not spec.get("ignore_stop"):
            raise JobStopped("stopped")
        ticks += 1
        ctx.progress(ticks, 1.0 / ticks, pid=os.getpid())
        time.sleep(0.05)
    _mark(spec, ctx, execution, "done")
    return {"ticks": ticks, "execution": execution, "pid": os.getpid()}


def optuna_runner(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    """Minimises x^2 with Optuna in ``ctx.optuna_storage`` / ``ctx.study_name`` until the study
    has ``spec["trials"]`` complete trials (of any attempt), ``spec["sleep"]`` s per trial.
    Each trial carries the execution id, so a test can see which attempts contributed."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    execution = uuid.uuid4().hex
    _mark(spec, ctx, execution, "start")
    study = optuna.create_study(
        study_name=ctx.study_name, storage=ctx.optuna_storage, load_if_exists=True
    )
    done = optuna.trial.TrialState.COMPLETE
    total = len(study.get_trials(deepcopy=False, states=(done,)))
    mine = 0
    while total < int(spec["trials"]):
        if ctx.should_stop():
            raise JobStopped("stopped")
        trial = study.ask()
        trial.set_user_attr("execution", execution)
        x = trial.suggest_float("x", -1.0, 1.0)
        time.sleep(float(spec.get("sleep", 0.0)))
        study.tell(trial, x * x)
        mine += 1
        total = len(study.get_trials(deepcopy=False, states=(done,)))
        ctx.progress(
            total, study.best_value, execution=execution, attempt_trials=mine, pid=os.getpid()
        )
    _mark(spec, ctx, execution, "done")
    return {"execution": execution, "trials": total, "best": study.best_value}
