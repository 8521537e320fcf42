"""Errors of the job queue, all within the hierarchy of `models.errors`.

`api/` maps them by their base classes: `JobNotFound` is a `NotFound`, `JobConflict` and
`IdempotencyConflict` are `Conflict`s, `InvalidCursor` is an `InvalidInput` (field ``cursor``).
`QuotaExceeded` (too many active jobs of one owner) is meant for 429.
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
    """A pagination cursor not of the form this store hands out (``j1.<digits>``)."""

    def __init__(self, message: str = "not a page cursor (j1.<digits>, as next_cursor gives)") -> None:
        super().__init__("cursor", message)


class QuotaExceeded(TunerError):
    """The owner already has the most queued + running jobs allowed (HTTP 429)."""

    def __init__(self, owner: str | None, limit: int) -> None:
        self.owner = owner
        self.limit = limit
        super().__init__(
            f"tenant {owner!r} already has {limit} queued or running jobs (the most allowed); "
            "retry when one finished"
        )

    def __reduce__(self) -> tuple[type, tuple[str | None, int]]:
        return (type(self), (self.owner, self.limit))


class NoSuchPage(NotFound):
    """A well-formed pagination cursor that no page handed out (HTTP 404)."""

    def __init__(self, cursor: str) -> None:
        self.cursor = cursor
        super().__init__("page", f"no such page: cursor {cursor!r} was not returned by a page")

    def __reduce__(self) -> tuple[type, tuple[str]]:  # type: ignore[override]
        return (type(self), (self.cursor,))


class StoreUnavailable(TunerError):
    """The job database cannot be reached (or its schema cannot be brought to head)."""
