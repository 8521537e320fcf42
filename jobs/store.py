"""The job store: the durable queue of tuning jobs that the API submits to and workers lease from.

Life of a job::

    queued --claim--> running --complete--> succeeded
      ^  |               |  |---fail------> failed
      |  |               |  |---mark_cancelled / cancel while running --> cancelled
      |  +--cancel-------|--+---------------------------------------------> cancelled
      +--requeue / lease expired (attempts < max_attempts)
                         +--lease expired (attempts == max_attempts) -----> failed

Every write by a worker is fenced by the ``lease_token`` handed out by `claim`: once a lease has
expired and was rescued, the old holder's `heartbeat`/`complete`/`fail`/... return False and write
nothing. `attempts` counts claims (a `requeue` gives its attempt back). `version` grows by one on
every change of the row (use it for ETags).

`jobs.connect.open_store(url)` is the one constructor; it runs the Alembic migrations to head.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from datetime import datetime
from enum import StrEnum
from typing import Any, Protocol, runtime_checkable


class JobState(StrEnum):
    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"

    @property
    def finished(self) -> bool:
        """True for the terminal states (succeeded, failed, cancelled)."""
        return self in TERMINAL_STATES


TERMINAL_STATES = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED})

DEFAULT_KIND = "tuning"
CALIBRATION_KIND = "calibration"
CAMPAIGN_ROUND_KIND = "campaign-round"
"""Job kinds (`Job.kind`): what the spec is and which runner a worker gives it. One queue holds
them all: same leases, retries, fencing, cancel and quota; each API lists only its own kind."""


def study_name(job_id: str) -> str:
    """The Optuna study that holds a tuning job's trials (kept across its attempts)."""
    return f"job-{job_id}"


@dataclass(frozen=True)
class Job:
    """A snapshot of one job row. Datetimes are timezone-aware UTC.

    `lease_*` are set only while running. `started_at` is the start of the current (or last)
    attempt. `progress` is the latest one reported, kept across attempts until the next attempt
    reports. A job that finishes before its worker sees a cancel request ends succeeded (with
    `cancel_requested` true).
    """

    id: str
    state: JobState
    spec: dict[str, Any]
    idempotency_key: str | None
    attempts: int
    max_attempts: int
    lease_owner: str | None
    lease_token: str | None
    lease_expires_at: datetime | None
    heartbeat_at: datetime | None
    progress: dict[str, Any]
    result: dict[str, Any] | None
    error: str | None
    cancel_requested: bool
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    updated_at: datetime
    version: int
    owner: str | None = None
    """The tenant that submitted the job; None: submitted without auth, or before owners were
    recorded (such jobs are visible to admins only once auth is on)."""
    kind: str = DEFAULT_KIND
    """``tuning`` or ``calibration`` (see `DEFAULT_KIND`); its large inputs (a calibration's
    recorded runs) are not part of the snapshot: `JobStore.inputs` reads them."""

    @property
    def finished(self) -> bool:
        return self.state.finished

    def to_dict(self, *, include_lease_token: bool = False) -> dict[str, Any]:
        """JSON-ready dict (ISO-8601 datetimes); the lease token is left out unless asked for."""
        d = asdict(self)
        d["state"] = self.state.value
        for k, v in d.items():
            if isinstance(v, datetime):
                d[k] = v.isoformat()
        if not include_lease_token:
            del d["lease_token"]
        return d


@dataclass(frozen=True)
class Heartbeat:
    """Answer to a heartbeat: whether the caller still holds the lease, and whether to cancel."""

    lease_ok: bool
    cancel_requested: bool


JobPage = tuple[list[Job], str | None]
"""A page of `JobStore.list`: the jobs (newest first) and the cursor of the next page, or None."""


@runtime_checkable
class JobStore(Protocol):
    """What the API and the workers need from the queue. All methods are thread-safe."""

    def submit(
        self,
        spec: dict[str, Any],
        *,
        idempotency_key: str | None = None,
        max_attempts: int = 3,
        owner: str | None = None,
        max_active: int | None = None,
        kind: str = DEFAULT_KIND,
        inputs: dict[str, Any] | None = None,
    ) -> tuple[Job, bool]:
        """Enqueue a job of `kind` owned by `owner`, with its `inputs` (JSON, stored in the same
        insert: nothing is stored half); returns (job, created). A known idempotency key
        returns the existing job with created=False (`IdempotencyConflict` if the spec or the
        kind differs; put a digest of the inputs into the spec so that they count).
        With `max_active`, `QuotaExceeded` if `owner` already has that many queued + running
        jobs (checked atomically with the insert; a replay is never refused)."""
        ...

    def get(self, job_id: str) -> Job:
        """The job; raises `JobNotFound`."""
        ...

    def peek(self, job_id: str, kind: str | None = None) -> tuple[int, str | None] | None:
        """(version, owner) of the job (of that `kind`, when given), or None if there is none:
        a cheap read for caches."""
        ...

    def inputs(self, job_id: str) -> dict[str, Any]:
        """The job's inputs as submitted ({} if none); raises `JobNotFound`."""
        ...

    def list(
        self,
        *,
        state: JobState | None = None,
        limit: int = 50,
        cursor: str | None = None,
        owner: str | None = None,
        kind: str | None = None,
    ) -> JobPage:
        """Jobs newest first (only `owner`'s, only of `kind`, when given), `limit` (1..1000) at
        a time; pass the returned cursor for the next page. A malformed cursor raises `InvalidCursor` (an
        `InvalidInput` on field ``cursor``)."""
        ...

    def active_count(self, owner: str | None) -> int:
        """Queued + running jobs of `owner` (None: of no owner), of every kind."""
        ...

    def claim(self, worker_id: str, lease_s: float) -> Job | None:
        """Atomically lease the oldest queued job of any kind (after rescuing expired leases),
        or None."""
        ...

    def heartbeat(
        self, job_id: str, lease_token: str, lease_s: float, progress: dict[str, Any] | None = None
    ) -> Heartbeat:
        """Renew the lease for `lease_s` from now and store `progress` (if given)."""
        ...

    def complete(self, job_id: str, lease_token: str, result: dict[str, Any]) -> bool:
        """running -> succeeded with `result`; False (no write) if the lease was lost."""
        ...

    def fail(self, job_id: str, lease_token: str, error: str) -> bool:
        """running -> failed with `error` (terminal, not retried); False if the lease was lost."""
        ...

    def requeue(self, job_id: str, lease_token: str) -> bool:
        """Give the job back (running -> queued) without using up an attempt; a job whose cancel
        was requested goes to cancelled instead. False if the lease was lost."""
        ...

    def mark_cancelled(self, job_id: str, lease_token: str) -> bool:
        """running -> cancelled; False if the lease was lost."""
        ...

    def request_cancel(self, job_id: str) -> Job:
        """queued -> cancelled at once; running -> cancel_requested=True (the worker stops it);
        finished -> `JobConflict`. Unknown id -> `JobNotFound`."""
        ...

    def rescue_expired(self) -> int:
        """Expired running leases -> queued (attempts < max_attempts), else failed
        ("lease expired N times"), or cancelled if a cancel was requested. Returns how many."""
        ...

    def counts(self) -> dict[str, int]:
        """Number of jobs per state, every state present."""
        ...

    def ping(self) -> None:
        """Raise `StoreUnavailable` if the database cannot be reached."""
        ...

    def close(self) -> None:
        """Release the connections."""
        ...


@dataclass(frozen=True)
class Campaign:
    """A rig campaign: its `campaign.yaml` fields (`spec`), owner and counts. `version` grows
    with every run uploaded and round started (use it for ETags)."""

    id: str
    owner: str | None
    spec: dict[str, Any]
    idempotency_key: str | None
    created_at: datetime
    updated_at: datetime
    version: int
    runs: int = 0
    rounds: int = 0


@dataclass(frozen=True)
class CampaignRun:
    """One logged run of a campaign (its CSV text is read by `CampaignStore.run_text`)."""

    campaign_id: str
    name: str
    sha256: str
    rows: int
    uploaded_at: datetime


@dataclass(frozen=True)
class Round:
    """Round `n` of a campaign and its job (kind ``campaign-round``)."""

    campaign_id: str
    n: int
    job: Job


CampaignPage = tuple[list[Campaign], str | None]
RoundBuilder = Callable[[dict[str, str], list[Round]], tuple[dict[str, Any], dict[str, Any]]]
"""What `CampaignStore.start_round` calls, inside its transaction, with the campaign's runs
({name: CSV text}) and its earlier rounds: returns the round job's (spec, inputs), or raises
`InvalidInput` to refuse the round (nothing is stored)."""


@runtime_checkable
class CampaignStore(Protocol):
    """Rig campaigns in the job database (`SqlJobStore` implements it next to `JobStore`).
    Rounds are jobs of kind ``campaign-round`` in the one queue. Thread-safe."""

    def create_campaign(
        self, spec: dict[str, Any], *, owner: str | None = None, idempotency_key: str | None = None
    ) -> tuple[Campaign, bool]:
        """Store a campaign; (campaign, created). A known idempotency key returns its campaign
        (created=False; `IdempotencyConflict` if the spec differs)."""
        ...

    def get_campaign(self, campaign_id: str) -> Campaign:
        """The campaign; raises `CampaignNotFound`."""
        ...

    def list_campaigns(
        self, *, owner: str | None = None, limit: int = 50, cursor: str | None = None
    ) -> CampaignPage:
        """Campaigns newest first (only `owner`'s when given), paged as `JobStore.list`."""
        ...

    def add_runs(
        self, campaign_id: str, runs: dict[str, tuple[str, str, int]]
    ) -> list[tuple[CampaignRun, bool]]:
        """Store runs {name: (CSV text, sha256, rows)} all or none; per run (run, created): a
        name already there with the same sha256 is kept (created=False), with another one is
        `RunConflict` (nothing stored). `CampaignNotFound` for an unknown campaign."""
        ...

    def list_runs(self, campaign_id: str) -> list[CampaignRun]:
        """The campaign's runs by upload order."""
        ...

    def run_text(self, campaign_id: str, name: str) -> tuple[CampaignRun, str]:
        """(run, its CSV text); raises `RunNotFound`."""
        ...

    def start_round(
        self,
        campaign_id: str,
        build: RoundBuilder,
        *,
        owner: str | None = None,
        max_active: int | None = None,
        idempotency_key: str | None = None,
        max_attempts: int = 3,
    ) -> tuple[Round, bool]:
        """Enqueue the campaign's next round as one job (spec and inputs from `build`),
        atomically: `RoundConflict` while its last round is queued or running; a last round
        that failed or was cancelled is started again under its number; quota and idempotency
        as `JobStore.submit` (a known key returns its round, created=False)."""
        ...

    def list_rounds(self, campaign_id: str) -> list[Round]:
        """The campaign's rounds, 0 first."""
        ...

    def get_round(self, campaign_id: str, n: int) -> Round:
        """Round `n`; raises `RoundNotFound`."""
        ...


@runtime_checkable
class CampaignJobStore(JobStore, CampaignStore, Protocol):
    """Both halves in one database (`SqlJobStore`): what the campaign API needs."""
