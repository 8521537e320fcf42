"""The tuner as a job runner: the contract the job queue (`jobs/`) calls.

- `validate_job(spec)` -> normalised spec dict; raises `models.errors.InvalidInput` naming the field.
- `run_job(spec, ctx)` -> the gain-set document (dict, spec section 11).

`ctx` is any object with:
    ctx.progress(simulations: int, best_objective: float | None, **extra) -> None
    ctx.should_stop() -> bool          # cancelled or draining: return early, raise JobStopped
    ctx.optuna_storage: str | None     # SQLAlchemy URL for Optuna's RDB storage (same database)
    ctx.study_name: str                # stable per job, so a retried job continues its trials
"""

from __future__ import annotations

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
    raise NotImplementedError("filled in by the tuner (issue 3)")


def run_job(spec: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    """Run one tuning job; return its gain-set document."""
    raise NotImplementedError("filled in by the tuner (issue 3)")
