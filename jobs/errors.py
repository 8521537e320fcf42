"""Errors of the job queue, all within the hierarchy of `models.errors`.

`api/` maps them by their base classes: `JobNotFound` is a `NotFound`, `JobConflict` and
`IdempotencyConflict` are `Conflict`s, `InvalidCursor` is an `InvalidInput` (field ``cursor``).
`StoreUnavailable` (the database cannot be reached) is meant for 503 / a failing readiness probe.
"""

from __future__ import annotations

from models.errors import Conflict, InvalidInput, NotFound, TunerError


class JobNotFound(NotFound):
    """No job has this id."""

    def __init__(self, job_id: str) -> None:
        self.job_id = job_id
        super().__init__("job", f"job {job_id!r} not found")


class JobConflict(Conflict):
    """The job is not in a state that allows the operation (e.g. cancelling a finished job)."""

    def __init__(self, job_id: str, state: str, message: str) -> None:
        self.job_id = job_id
        self.state = state
        super().__init__(message)


class IdempotencyConflict(Conflict):
    """An idempotency key was reused with a different job spec."""

    def __init__(self, key: str, job_id: str) -> None:
        self.key = key
        self.job_id = job_id
        super().__init__(
            f"idempotency key {key!r} was already used for job {job_id} with another spec"
        )


class InvalidCursor(InvalidInput):
    """A pagination cursor that this store did not hand out."""

    def __init__(self, message: str = "not a cursor returned by a previous page") -> None:
        super().__init__("cursor", message)


class StoreUnavailable(TunerError):
    """The job database cannot be reached (or its schema cannot be brought to head)."""
