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


class CampaignNotFound(NotFound):
    """No campaign has this id (or it is another tenant's)."""

    def __init__(self, campaign_id: str) -> None:
        self.campaign_id = campaign_id
        super().__init__("campaign", f"campaign {campaign_id!r} not found")

    def __reduce__(self) -> tuple[type, tuple[str]]:  # type: ignore[override]
        return (type(self), (self.campaign_id,))


class RunNotFound(NotFound):
    """The campaign has no run of this name."""

    def __init__(self, campaign_id: str, name: str) -> None:
        self.campaign_id, self.name = campaign_id, name
        super().__init__("run", f"campaign {campaign_id!r} has no run {name!r}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return (type(self), (self.campaign_id, self.name))


class RoundNotFound(NotFound):
    """The campaign has no round of this number."""

    def __init__(self, campaign_id: str, n: int) -> None:
        self.campaign_id, self.n = campaign_id, n
        super().__init__("round", f"campaign {campaign_id!r} has no round {n}")

    def __reduce__(self) -> tuple[type, tuple[str, int]]:  # type: ignore[override]
        return (type(self), (self.campaign_id, self.n))


class RunConflict(Conflict):
    """A run of this name is already stored with other contents (runs are never replaced)."""

    def __init__(self, campaign_id: str, name: str) -> None:
        self.campaign_id, self.name = campaign_id, name
        super().__init__(
            f"campaign {campaign_id!r} already has a run {name!r} with other contents (runs are "
            "never replaced: upload it under a new name)"
        )

    def __reduce__(self) -> tuple[type, tuple[str, str]]:
        return (type(self), (self.campaign_id, self.name))


class RoundConflict(Conflict):
    """Another round of the campaign is queued or running."""

    def __init__(self, campaign_id: str, n: int, state: str) -> None:
        self.campaign_id, self.n, self.state = campaign_id, n, state
        super().__init__(f"round {n} of campaign {campaign_id!r} is {state}: one round at a time")

    def __reduce__(self) -> tuple[type, tuple[str, int, str]]:
        return (type(self), (self.campaign_id, self.n, self.state))


class NoSafeGains(InvalidInput):
    """The round finished without gains it calls safe (HTTP 422 naming why)."""

    def __init__(self, n: int, reason: str) -> None:
        self.n, self.reason = n, reason
        super().__init__("round", f"round {n} found no gains it can call safe: {reason}")

    def __reduce__(self) -> tuple[type, tuple[int, str]]:  # type: ignore[override]
        return (type(self), (self.n, self.reason))
