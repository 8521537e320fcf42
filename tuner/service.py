"""The tuner as a job runner: the contract the job queue (`jobs/`) calls.

- `validate_job(spec)` -> normalised spec dict; raises `models.errors.InvalidInput` naming the field.
  Scenario strings must be preset names: the service never reads a file a client names.
- `run_job(spec, ctx)` -> the gain-set document (dict, spec section 11).

`ctx` is any object with:
    ctx.progress(simulations: int, best_objective: float | None, **extra) -> None
    ctx.should_stop() -> bool          # cancelled or draining: return early, raise JobStopped
    ctx.optuna_storage: str | None     # SQLAlchemy URL for Optuna's RDB storage (same database)
    ctx.study_name: str                # stable per job, so a retried job continues its trials
    ctx.dask_address: str | None       # optional: a Dask scheduler for the simulations
                                       # (else $TUNER_DASK_ADDRESS, else local threads)

An unreachable scheduler at the start raises `InvalidInput` naming its address (the job fails);
a scheduler lost mid-job raises `tuner.executor.ExecutorLost` (`retry_job`: the queue requeues).
"""

from __future__ import annotations

import os
from typing import Any, Protocol

from models.errors import TunerError


class JobStopped(TunerError):
    """Raised by `run_job` when `ctx.should_stop()` turned true before the job finished."""


class JobContext(Protocol):
    optuna_storage: str | None
    study_name: str

    def progress(self, simulations: int, best_objective: float | None, **extra: Any) -> None: ...

    def should_stop(self) -> bool: ...


def validate_job(spec: dict[str, Any]) -> dict[str, Any]:
    """Validate a tuning job spec; return it normalised (defaults filled in)."""
    from tuner.jobspec import parse_job

    return parse_job(spec, allow_files=False).model_dump(mode="json", by_alias=True)


def run_job(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    """Run one tuning job; return its gain-set document. Progress goes to `ctx.progress`."""
    from tuner.executor import open_executor
    from tuner.jobspec import parse_job
    from tuner.search import Stopped
    from tuner.tune import run_tuning

    job = parse_job(spec, allow_files=False)
    budget = job.budget.max_simulations

    def progress(simulations: int, best: float | None, **extra: Any) -> None:
        ctx.progress(simulations, best, budget_simulations=budget, **extra)

    address = getattr(ctx, "dask_address", None)
    field = "dask_address"
    if not address and (address := os.environ.get("TUNER_DASK_ADDRESS")):
        field = "TUNER_DASK_ADDRESS"
    try:
        with open_executor(address, field=field) as executor:
            return run_tuning(
                job, storage=ctx.optuna_storage, study_name=ctx.study_name, progress=progress,
                should_stop=ctx.should_stop, executor=executor,
            )
    except Stopped:
        raise JobStopped("stopped before the end of the search") from None
