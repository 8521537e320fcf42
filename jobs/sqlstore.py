"""`JobStore` on SQLAlchemy 2: SQLite (file, WAL) and PostgreSQL (psycopg 3).

Concurrency: on SQLite every writing transaction starts with ``BEGIN IMMEDIATE`` (one writer at
a time, others wait up to the busy timeout), so the claim's ``UPDATE ... RETURNING`` is atomic.
On PostgreSQL (READ COMMITTED) the claim picks its row with ``SELECT ... FOR UPDATE SKIP
LOCKED``, so concurrent claimers never block on or take the same job; fenced writes are
single-row ``UPDATE ... WHERE lease_token = :token``.

Times come from the application clock (UTC); workers on several hosts need synchronised clocks
(NTP) — a skew shortens or lengthens leases by that much.
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from uuid import uuid4

import sqlalchemy as sa
from sqlalchemy.dialects import postgresql as pg_dialect
from sqlalchemy.dialects import sqlite as sqlite_dialect
from sqlalchemy.engine import Connection, Engine, Row
from sqlalchemy.pool import StaticPool

from jobs.campaignstore import CampaignStoreMixin
from jobs.errors import (
    IdempotencyConflict,
    JobConflict,
    JobNotFound,
    NoSuchPage,
    QuotaExceeded,
    StoreUnavailable,
)
from jobs.schema import KINDS, UTCDateTime, jobs
from jobs.sqlrows import JOB_COLUMNS, json_doc
from jobs.sqlrows import decode_cursor as _decode_cursor
from jobs.sqlrows import dumps as _dumps
from jobs.sqlrows import encode_cursor as _encode_cursor
from jobs.store import DEFAULT_KIND, Heartbeat, Job, JobPage, JobState
from models.errors import InvalidInput

log = logging.getLogger(__name__)

MAX_PAGE = 1000
MIGRATION_LOCK_KEY = 0x6A6F6273  # pg advisory lock id ("jobs") held while migrating
_UNAVAILABLE = (sa.exc.OperationalError, sa.exc.InterfaceError, sa.exc.TimeoutError)

Q, R = JobState.QUEUED.value, JobState.RUNNING.value
S, F, C = JobState.SUCCEEDED.value, JobState.FAILED.value, JobState.CANCELLED.value


def _utcnow() -> datetime:
    return datetime.now(UTC)


def _check_lease(lease_s: float) -> timedelta:
    if (
        isinstance(lease_s, bool)
        or not isinstance(lease_s, int | float)
        or not (math.isfinite(lease_s) and lease_s > 0)
    ):
        raise InvalidInput("lease_s", "must be a positive number of seconds")
    return timedelta(seconds=float(lease_s))


def _at(value: datetime) -> sa.BindParameter[datetime]:
    return sa.literal(value, UTCDateTime())


_CLEAR_LEASE: dict[str, Any] = {"lease_owner": None, "lease_token": None, "lease_expires_at": None}
_COLS = JOB_COLUMNS


class SqlJobStore(CampaignStoreMixin):
    """The SQL job store (and `jobs.store.CampaignStore`); build it with `jobs.connect.open_store`."""

    def __init__(
        self,
        url: str,
        *,
        clock: Callable[[], datetime] | None = None,
        busy_timeout_s: float = 30.0,
    ) -> None:
        self.url = url
        self._clock = clock or _utcnow
        u = sa.make_url(url)
        self.backend = u.get_backend_name()
        self.optuna_storage_url: str | None = url
        """The same database for Optuna's RDB storage (SQLite: with our busy timeout; None for
        an in-memory database, which another engine cannot share)."""
        common: dict[str, Any] = {"json_serializer": _dumps, "json_deserializer": json.loads}
        self._lock: AbstractContextManager[Any] = nullcontext()
        if self.backend == "sqlite":
            memory = not u.database or u.database == ":memory:" or "mode=memory" in url
            if memory:
                # One shared connection; the lock serialises its transactions across threads.
                self.optuna_storage_url = None
                self._lock = threading.RLock()
                engine = sa.create_engine(
                    u,
                    poolclass=StaticPool,
                    connect_args={"check_same_thread": False},
                    **common,
                )
            else:
                assert u.database is not None
                Path(u.database).expanduser().parent.mkdir(parents=True, exist_ok=True)
                if "timeout" not in u.query:
                    with_timeout = u.update_query_dict({"timeout": str(busy_timeout_s)})
                    self.optuna_storage_url = with_timeout.render_as_string(hide_password=False)
                engine = sa.create_engine(
                    u,
                    connect_args={"timeout": busy_timeout_s, "check_same_thread": False},
                    **common,
                )
            _install_sqlite_hooks(engine, busy_timeout_s, wal=not memory)
        elif self.backend == "postgresql":
            engine = sa.create_engine(u, pool_pre_ping=True, **common)
        else:
            raise InvalidInput(
                "database_url", f"unsupported database {self.backend!r} (use sqlite or postgresql)"
            )
        self._engine: Engine = engine
        self._param = "%s" if self.backend == "postgresql" else "?"  # the DBAPI's paramstyle

    # -- plumbing ---------------------------------------------------------------------------

    def __repr__(self) -> str:
        return f"SqlJobStore({self._engine.url!r})"

    @property
    def engine(self) -> Engine:
        return self._engine

    def _now(self) -> datetime:
        now = self._clock()
        if now.tzinfo is None:
            raise ValueError("the store's clock must return timezone-aware datetimes")
        return now.astimezone(UTC)

    @contextmanager
    def _tx(self, *, write: bool) -> Iterator[Connection]:
        """One transaction; SQLite write transactions take the write lock up front."""
        try:
            with self._lock, self._engine.connect() as conn:
                conn.execution_options(jobs_write=write)
                with conn.begin():
                    yield conn
        except _UNAVAILABLE as e:
            raise StoreUnavailable(
                f"job database unavailable: {getattr(e, 'orig', None) or e}"
            ) from e

    @staticmethod
    def _job(row: Row[Any]) -> Job:
        m = row._mapping
        return Job(
            id=m["id"],
            state=JobState(m["state"]),
            spec=m["spec"],
            idempotency_key=m["idempotency_key"],
            attempts=m["attempts"],
            max_attempts=m["max_attempts"],
            lease_owner=m["lease_owner"],
            lease_token=m["lease_token"],
            lease_expires_at=m["lease_expires_at"],
            heartbeat_at=m["heartbeat_at"],
            progress=m["progress"] if m["progress"] is not None else {},
            result=m["result"],
            error=m["error"],
            cancel_requested=bool(m["cancel_requested"]),
            created_at=m["created_at"],
            started_at=m["started_at"],
            finished_at=m["finished_at"],
            updated_at=m["updated_at"],
            version=m["version"],
            owner=m["owner"],
            kind=m["kind"],
        )

    def _insert(self) -> Any:
        return (pg_dialect if self.backend == "postgresql" else sqlite_dialect).insert(jobs)

    def migrate(self) -> None:
        """Run the Alembic migrations (`jobs/migrations`) to head; safe to run concurrently."""
        from alembic import command
        from alembic.config import Config

        cfg = Config()
        cfg.set_main_option("script_location", "jobs:migrations")
        with self._tx(write=True) as conn:
            if self.backend == "postgresql":
                conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK_KEY})
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, "head")

    # -- the API side -----------------------------------------------------------------------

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
        if not isinstance(spec, dict):
            raise InvalidInput("spec", "must be a JSON object")
        doc = json_doc(spec, "spec")
        if kind not in KINDS:
            raise InvalidInput("kind", f"must be one of {list(KINDS)}")
        if inputs is not None and not isinstance(inputs, dict):
            raise InvalidInput("inputs", "must be a JSON object")
        inputs_doc = None if inputs is None else json_doc(inputs, "inputs")
        if isinstance(max_attempts, bool) or not isinstance(max_attempts, int) or max_attempts < 1:
            raise InvalidInput("max_attempts", "must be an integer >= 1")
        if idempotency_key is not None and not (
            isinstance(idempotency_key, str) and 1 <= len(idempotency_key) <= 255
        ):
            raise InvalidInput("idempotency_key", "must be a string of 1 to 255 characters")
        if owner is not None and not (isinstance(owner, str) and 1 <= len(owner) <= 255):
            raise InvalidInput("owner", "must be a string of 1 to 255 characters")
        now = self._now()
        values = {
            "id": uuid4().hex,
            "state": Q,
            "spec": doc,
            "idempotency_key": idempotency_key,
            "attempts": 0,
            "max_attempts": max_attempts,
            "progress": {},
            "result": None,
            "cancel_requested": False,
            "created_at": now,
            "updated_at": now,
            "version": 1,
            "owner": owner,
            "kind": kind,
            "inputs": inputs_doc,
        }
        by_key = sa.select(*_COLS).where(jobs.c.idempotency_key == idempotency_key)
        with self._tx(write=True) as conn:
            if max_active is not None:
                replay = None
                if idempotency_key is not None:
                    replay = conn.execute(by_key).one_or_none()
                if replay is None:
                    if self.backend == "postgresql":  # one owner's submissions one at a time
                        conn.execute(
                            sa.select(sa.func.pg_advisory_xact_lock(sa.func.hashtext(owner or "")))
                        )
                    if self._active(conn, owner) >= max_active:
                        raise QuotaExceeded(owner, max_active)
            stmt = self._insert().values(values).returning(*_COLS)
            if idempotency_key is not None:
                stmt = stmt.on_conflict_do_nothing(index_elements=["idempotency_key"])
            row = conn.execute(stmt).one_or_none()
            if row is not None:
                return self._job(row), True
            existing = conn.execute(by_key).one()
        job = self._job(existing)
        if job.spec != doc or job.kind != kind:
            assert idempotency_key is not None
            raise IdempotencyConflict(idempotency_key, job.id)
        return job, False

    def get(self, job_id: str) -> Job:
        with self._tx(write=False) as conn:
            row = conn.execute(sa.select(*_COLS).where(jobs.c.id == job_id)).one_or_none()
        if row is None:
            raise JobNotFound(job_id)
        return self._job(row)

    @staticmethod
    def _active(conn: Connection, owner: str | None) -> int:
        mine = jobs.c.owner.is_(None) if owner is None else jobs.c.owner == owner
        q = sa.select(sa.func.count()).where(mine, jobs.c.state.in_((Q, R)))
        return int(conn.execute(q).scalar_one())

    def active_count(self, owner: str | None) -> int:
        with self._tx(write=False) as conn:
            return self._active(conn, owner)

    def list(
        self,
        *,
        state: JobState | None = None,
        limit: int = 50,
        cursor: str | None = None,
        owner: str | None = None,
        kind: str | None = None,
    ) -> JobPage:
        if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= MAX_PAGE:
            raise InvalidInput("limit", f"must be an integer from 1 to {MAX_PAGE}")
        q = sa.select(*_COLS).order_by(jobs.c.seq.desc()).limit(limit + 1)
        if state is not None:
            try:
                q = q.where(jobs.c.state == JobState(state).value)
            except ValueError:
                raise InvalidInput(
                    "state", f"must be one of {[s.value for s in JobState]}"
                ) from None
        after = None if cursor is None else _decode_cursor(cursor)
        if after is not None:
            q = q.where(jobs.c.seq < after)
        if owner is not None:
            q = q.where(jobs.c.owner == owner)
        if kind is not None:
            q = q.where(jobs.c.kind == kind)
        with self._tx(write=False) as conn:
            if after is not None:
                issued = sa.select(jobs.c.seq).where(jobs.c.seq == after)
                if conn.execute(issued).one_or_none() is None:
                    raise NoSuchPage(cursor or "")
            rows = conn.execute(q).all()
        page = [self._job(r) for r in rows[:limit]]
        nxt = _encode_cursor(rows[limit - 1].seq) if len(rows) > limit else None
        return page, nxt

    def request_cancel(self, job_id: str) -> Job:
        now = self._now()
        with self._tx(write=True) as conn:
            row = conn.execute(
                sa.select(*_COLS).where(jobs.c.id == job_id).with_for_update()
            ).one_or_none()
            if row is None:
                raise JobNotFound(job_id)
            if row.state == Q:
                values: dict[str, Any] = {"state": C, "finished_at": now}
            elif row.state == R and not row.cancel_requested:
                values = {}
            elif row.state == R:
                return self._job(row)
            else:
                raise JobConflict(job_id, row.state, f"job {job_id} is already {row.state}")
            values.update(cancel_requested=True, updated_at=now, version=jobs.c.version + 1)
            row = conn.execute(
                sa.update(jobs).where(jobs.c.seq == row.seq).values(values).returning(*_COLS)
            ).one()
        return self._job(row)

    def counts(self) -> dict[str, int]:
        q = sa.select(jobs.c.state, sa.func.count()).group_by(jobs.c.state)
        with self._tx(write=False) as conn:
            found = {state: n for state, n in conn.execute(q).all()}
        return {s.value: int(found.get(s.value, 0)) for s in JobState}

    def inputs(self, job_id: str) -> dict[str, Any]:
        with self._tx(write=False) as conn:
            row = conn.execute(sa.select(jobs.c.inputs).where(jobs.c.id == job_id)).one_or_none()
        if row is None:
            raise JobNotFound(job_id)
        return dict(row.inputs or {})

    def peek(self, job_id: str, kind: str | None = None) -> tuple[int, str | None] | None:
        # The status path's cheap read: one indexed SELECT on a pooled DBAPI connection, no
        # ORM/Core compile, no JSON decoding (a full `get` costs ~10x as much).
        sql = f"SELECT version, owner FROM jobs WHERE id = {self._param}"
        params: tuple[str, ...] = (job_id,)
        if kind is not None:
            sql += f" AND kind = {self._param}"
            params = (job_id, kind)
        dbapi = self._engine.dialect.loaded_dbapi
        try:
            with self._lock:
                raw = self._engine.raw_connection()
                try:
                    cur = raw.cursor()
                    try:
                        cur.execute(sql, params)
                        row = cur.fetchone()
                    finally:
                        cur.close()
                    if self.backend == "postgresql":
                        raw.rollback()  # end the read's implicit transaction
                finally:
                    raw.close()
        except dbapi.OperationalError as e:
            raise StoreUnavailable(f"job database unavailable: {e}") from e
        return None if row is None else (int(row[0]), row[1])

    def ping(self) -> None:
        try:
            with self._lock, self._engine.connect() as conn:
                conn.exec_driver_sql("SELECT 1").scalar_one()
        except sa.exc.SQLAlchemyError as e:
            raise StoreUnavailable(f"job database unavailable: {e}") from e

    def close(self) -> None:
        self._engine.dispose()

    # -- the worker side --------------------------------------------------------------------

    def _rescue(self, conn: Connection, now: datetime) -> int:
        expired = sa.and_(jobs.c.state == R, jobs.c.lease_expires_at < _at(now))
        used_up = jobs.c.attempts >= jobs.c.max_attempts
        cancel = jobs.c.cancel_requested
        rows = conn.execute(
            sa.update(jobs)
            .where(expired)
            .values(
                state=sa.case((cancel, C), (used_up, F), else_=Q),
                error=sa.case(
                    (cancel, jobs.c.error),
                    (
                        used_up,
                        sa.literal("lease expired ")
                        + sa.cast(jobs.c.attempts, sa.String)
                        + sa.literal(" times"),
                    ),
                    else_=jobs.c.error,
                ),
                finished_at=sa.case((sa.or_(cancel, used_up), _at(now)), else_=jobs.c.finished_at),
                updated_at=now,
                version=jobs.c.version + 1,
                **_CLEAR_LEASE,
            )
            .returning(jobs.c.id, jobs.c.state, jobs.c.attempts)
        ).all()
        for job_id, state, attempts in rows:
            log.warning("job %s: lease expired (attempt %d) -> %s", job_id, attempts, state)
        return len(rows)

    def rescue_expired(self) -> int:
        now = self._now()
        with self._tx(write=True) as conn:
            return self._rescue(conn, now)

    def claim(self, worker_id: str, lease_s: float) -> Job | None:
        lease = _check_lease(lease_s)
        if not isinstance(worker_id, str) or not worker_id:
            raise InvalidInput("worker_id", "must be a non-empty string")
        now = self._now()
        oldest_queued = (
            sa.select(jobs.c.seq)
            .where(jobs.c.state == Q)
            .order_by(jobs.c.seq)
            .limit(1)
            .with_for_update(skip_locked=True)
            .scalar_subquery()
        )
        stmt = (
            sa.update(jobs)
            .where(jobs.c.seq == oldest_queued, jobs.c.state == Q)
            .values(
                state=R,
                attempts=jobs.c.attempts + 1,
                lease_owner=worker_id[:255],
                lease_token=uuid4().hex,
                lease_expires_at=now + lease,
                heartbeat_at=now,
                started_at=now,
                updated_at=now,
                version=jobs.c.version + 1,
            )
            .returning(*_COLS)
        )
        with self._tx(write=True) as conn:
            self._rescue(conn, now)
            row = conn.execute(stmt).one_or_none()
        return None if row is None else self._job(row)

    def _fenced(self, job_id: str, lease_token: str, values: dict[str, Any]) -> Row[Any] | None:
        now = self._now()
        values = {**values, "updated_at": now, "version": jobs.c.version + 1}
        stmt = (
            sa.update(jobs)
            .where(jobs.c.id == job_id, jobs.c.lease_token == lease_token, jobs.c.state == R)
            .values(values)
            .returning(jobs.c.cancel_requested, jobs.c.state)
        )
        with self._tx(write=True) as conn:
            return conn.execute(stmt).one_or_none()

    def heartbeat(
        self, job_id: str, lease_token: str, lease_s: float, progress: dict[str, Any] | None = None
    ) -> Heartbeat:
        lease = _check_lease(lease_s)
        now = self._now()
        values: dict[str, Any] = {"lease_expires_at": now + lease, "heartbeat_at": now}
        if progress is not None:
            if not isinstance(progress, dict):
                raise InvalidInput("progress", "must be a JSON object")
            values["progress"] = json_doc(progress, "progress")
        row = self._fenced(job_id, lease_token, values)
        if row is None:
            return Heartbeat(lease_ok=False, cancel_requested=False)
        return Heartbeat(lease_ok=True, cancel_requested=bool(row.cancel_requested))

    def _finish(self, job_id: str, lease_token: str, values: dict[str, Any]) -> bool:
        values = {**values, **_CLEAR_LEASE}
        values.setdefault("finished_at", self._now())
        return self._fenced(job_id, lease_token, values) is not None

    def complete(self, job_id: str, lease_token: str, result: dict[str, Any]) -> bool:
        if not isinstance(result, dict):
            raise InvalidInput("result", "must be a JSON object")
        return self._finish(job_id, lease_token, {"state": S, "result": json_doc(result, "result")})

    def fail(self, job_id: str, lease_token: str, error: str) -> bool:
        return self._finish(job_id, lease_token, {"state": F, "error": str(error)})

    def mark_cancelled(self, job_id: str, lease_token: str) -> bool:
        return self._finish(job_id, lease_token, {"state": C})

    def requeue(self, job_id: str, lease_token: str) -> bool:
        cancel = jobs.c.cancel_requested
        return self._finish(
            job_id,
            lease_token,
            {
                "state": sa.case((cancel, C), else_=Q),
                "attempts": sa.case((cancel, jobs.c.attempts), else_=jobs.c.attempts - 1),
                "finished_at": sa.case((cancel, _at(self._now())), else_=None),
            },
        )


def _install_sqlite_hooks(engine: Engine, busy_timeout_s: float, *, wal: bool) -> None:
    """Take over transaction control from pysqlite: WAL, busy timeout, explicit BEGINs."""

    @sa.event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # no implicit BEGINs; `_on_begin` issues ours
        cur = dbapi_conn.cursor()
        try:
            cur.execute(f"PRAGMA busy_timeout = {int(busy_timeout_s * 1000)}")
            if wal:
                cur.execute("PRAGMA journal_mode = WAL")
            cur.execute("PRAGMA synchronous = NORMAL")
        finally:
            cur.close()

    @sa.event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        write = conn.get_execution_options().get("jobs_write", False)
        conn.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")
