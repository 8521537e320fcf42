"""`CampaignStore` on SQLAlchemy (mixed into `jobs.sqlstore.SqlJobStore`: one database, the
same transactions and backends). A round is a job of kind ``campaign-round`` inserted in the
same transaction as its `campaign_rounds` row, so the "one round at a time" rule, the quota and
the idempotency key hold under concurrency (SQLite: ``BEGIN IMMEDIATE``; PostgreSQL: the
campaign row locked ``FOR UPDATE``)."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from datetime import datetime
from typing import Any
from uuid import uuid4

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Row

from jobs.errors import (
    CampaignNotFound,
    IdempotencyConflict,
    NoSuchPage,
    QuotaExceeded,
    RoundConflict,
    RoundNotFound,
    RunConflict,
    RunNotFound,
)
from jobs.schema import campaign_rounds, campaign_runs, campaigns, jobs
from jobs.sqlrows import JOB_COLUMNS, decode_cursor, encode_cursor, json_doc
from jobs.store import (
    CAMPAIGN_ROUND_KIND,
    Campaign,
    CampaignPage,
    CampaignRun,
    Job,
    JobState,
    Round,
    RoundBuilder,
)
from models.errors import InvalidInput

MAX_PAGE = 1000
_ACTIVE = (JobState.QUEUED.value, JobState.RUNNING.value)
_RUNJOB_COLUMNS = [c for c in campaign_runs.c if c.name != "text"]


class CampaignStoreMixin:
    """The campaign half of `SqlJobStore` (see `jobs.store.CampaignStore`)."""

    # provided by SqlJobStore
    _tx: Callable[..., AbstractContextManager[Connection]]
    _now: Callable[[], datetime]
    _job: Callable[[Row[Any]], Job]
    _active: Callable[[Connection, str | None], int]
    backend: str

    def _dialect_insert(self, table: sa.Table) -> Any:
        from sqlalchemy.dialects import postgresql, sqlite

        return (postgresql if self.backend == "postgresql" else sqlite).insert(table)

    @staticmethod
    def _campaign(row: Row[Any], runs: int = 0, rounds: int = 0) -> Campaign:
        m = row._mapping
        return Campaign(
            id=m["id"], owner=m["owner"], spec=m["spec"], idempotency_key=m["idempotency_key"],
            created_at=m["created_at"], updated_at=m["updated_at"], version=m["version"],
            runs=runs, rounds=rounds,
        )  # fmt: skip

    @staticmethod
    def _run(row: Row[Any]) -> CampaignRun:
        m = row._mapping
        return CampaignRun(m["campaign_id"], m["name"], m["sha256"], m["rows"], m["uploaded_at"])

    @staticmethod
    def _counts(conn: Connection, campaign_id: str) -> tuple[int, int]:
        runs = sa.select(sa.func.count()).where(campaign_runs.c.campaign_id == campaign_id)
        rounds = sa.select(sa.func.count()).where(campaign_rounds.c.campaign_id == campaign_id)
        return int(conn.execute(runs).scalar_one()), int(conn.execute(rounds).scalar_one())

    def _campaign_row(self, conn: Connection, campaign_id: str, *, lock: bool = False) -> Row[Any]:
        q = sa.select(campaigns).where(campaigns.c.id == campaign_id)
        if lock:
            q = q.with_for_update()
        row = conn.execute(q).one_or_none()
        if row is None:
            raise CampaignNotFound(campaign_id)
        return row

    def _bump(self, conn: Connection, campaign_id: str, now: datetime) -> None:
        conn.execute(
            sa.update(campaigns)
            .where(campaigns.c.id == campaign_id)
            .values(version=campaigns.c.version + 1, updated_at=now)
        )

    # -- campaigns ----------------------------------------------------------------------------

    def create_campaign(
        self, spec: dict[str, Any], *, owner: str | None = None, idempotency_key: str | None = None
    ) -> tuple[Campaign, bool]:

        if not isinstance(spec, dict):
            raise InvalidInput("spec", "must be a JSON object")
        doc = json_doc(spec, "spec")
        if idempotency_key is not None and not (
            isinstance(idempotency_key, str) and 1 <= len(idempotency_key) <= 255
        ):
            raise InvalidInput("idempotency_key", "must be a string of 1 to 255 characters")
        now = self._now()
        values = {
            "id": uuid4().hex, "owner": owner, "spec": doc, "idempotency_key": idempotency_key,
            "created_at": now, "updated_at": now, "version": 1,
        }  # fmt: skip
        stmt = self._dialect_insert(campaigns).values(values).returning(*campaigns.c)
        if idempotency_key is not None:
            stmt = stmt.on_conflict_do_nothing(index_elements=["idempotency_key"])
        with self._tx(write=True) as conn:
            row = conn.execute(stmt).one_or_none()
            if row is not None:
                return self._campaign(row), True
            existing = conn.execute(
                sa.select(campaigns).where(campaigns.c.idempotency_key == idempotency_key)
            ).one()
            counts = self._counts(conn, existing.id)
        campaign = self._campaign(existing, *counts)
        if campaign.spec != doc or campaign.owner != owner:
            assert idempotency_key is not None
            raise IdempotencyConflict(idempotency_key, campaign.id)
        return campaign, False

    def get_campaign(self, campaign_id: str) -> Campaign:
        with self._tx(write=False) as conn:
            row = self._campaign_row(conn, campaign_id)
            return self._campaign(row, *self._counts(conn, campaign_id))

    def list_campaigns(
        self, *, owner: str | None = None, limit: int = 50, cursor: str | None = None
    ) -> CampaignPage:

        if isinstance(limit, bool) or not isinstance(limit, int) or not 1 <= limit <= MAX_PAGE:
            raise InvalidInput("limit", f"must be an integer from 1 to {MAX_PAGE}")
        q = sa.select(campaigns).order_by(campaigns.c.seq.desc()).limit(limit + 1)
        after = None if cursor is None else decode_cursor(cursor)
        if after is not None:
            q = q.where(campaigns.c.seq < after)
        if owner is not None:
            q = q.where(campaigns.c.owner == owner)
        with self._tx(write=False) as conn:
            if after is not None:
                issued = sa.select(campaigns.c.seq).where(campaigns.c.seq == after)
                if conn.execute(issued).one_or_none() is None:
                    raise NoSuchPage(cursor or "")
            rows = conn.execute(q).all()
            page = [self._campaign(r, *self._counts(conn, r.id)) for r in rows[:limit]]
        nxt = encode_cursor(rows[limit - 1].seq) if len(rows) > limit else None
        return page, nxt

    # -- runs ---------------------------------------------------------------------------------

    def add_runs(
        self, campaign_id: str, runs: dict[str, tuple[str, str, int]]
    ) -> list[tuple[CampaignRun, bool]]:
        if not runs:
            raise InvalidInput("runs", "no run to store")
        now = self._now()
        out: list[tuple[CampaignRun, bool]] = []
        with self._tx(write=True) as conn:
            self._campaign_row(conn, campaign_id, lock=True)
            existing = {
                r.name: r
                for r in conn.execute(
                    sa.select(*_RUNJOB_COLUMNS).where(
                        campaign_runs.c.campaign_id == campaign_id,
                        campaign_runs.c.name.in_(list(runs)),
                    )
                ).all()
            }
            for name, (_text, sha, _rows) in runs.items():
                if name in existing and existing[name].sha256 != sha:
                    raise RunConflict(campaign_id, name)
            for name, (text, sha, rows) in runs.items():
                if name in existing:
                    out.append((self._run(existing[name]), False))
                    continue
                row = conn.execute(
                    sa.insert(campaign_runs)
                    .values(campaign_id=campaign_id, name=name, sha256=sha, rows=rows, text=text,
                            uploaded_at=now)  # fmt: skip
                    .returning(*_RUNJOB_COLUMNS)
                ).one()
                out.append((self._run(row), True))
            if any(created for _, created in out):
                self._bump(conn, campaign_id, now)
        return out

    def list_runs(self, campaign_id: str) -> list[CampaignRun]:
        with self._tx(write=False) as conn:
            self._campaign_row(conn, campaign_id)
            rows = conn.execute(
                sa.select(*_RUNJOB_COLUMNS)
                .where(campaign_runs.c.campaign_id == campaign_id)
                .order_by(campaign_runs.c.seq)
            ).all()
        return [self._run(r) for r in rows]

    def run_text(self, campaign_id: str, name: str) -> tuple[CampaignRun, str]:
        with self._tx(write=False) as conn:
            row = conn.execute(
                sa.select(campaign_runs).where(
                    campaign_runs.c.campaign_id == campaign_id, campaign_runs.c.name == name
                )
            ).one_or_none()
        if row is None:
            raise RunNotFound(campaign_id, name)
        return self._run(row), str(row.text)

    # -- rounds -------------------------------------------------------------------------------

    def _rounds(self, conn: Connection, campaign_id: str, n: int | None = None) -> list[Round]:

        q = (
            sa.select(campaign_rounds.c.n, *JOB_COLUMNS)
            .join(jobs, jobs.c.id == campaign_rounds.c.job_id)
            .where(campaign_rounds.c.campaign_id == campaign_id)
            .order_by(campaign_rounds.c.n)
        )
        if n is not None:
            q = q.where(campaign_rounds.c.n == n)
        return [Round(campaign_id, int(r.n), self._job(r)) for r in conn.execute(q).all()]

    def list_rounds(self, campaign_id: str) -> list[Round]:
        with self._tx(write=False) as conn:
            self._campaign_row(conn, campaign_id)
            return self._rounds(conn, campaign_id)

    def get_round(self, campaign_id: str, n: int) -> Round:
        with self._tx(write=False) as conn:
            found = self._rounds(conn, campaign_id, n)
        if not found:
            raise RoundNotFound(campaign_id, n)
        return found[0]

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

        if idempotency_key is not None and not (
            isinstance(idempotency_key, str) and 1 <= len(idempotency_key) <= 255
        ):
            raise InvalidInput("idempotency_key", "must be a string of 1 to 255 characters")
        now = self._now()
        with self._tx(write=True) as conn:
            self._campaign_row(conn, campaign_id, lock=True)
            if idempotency_key is not None:
                replay = conn.execute(
                    sa.select(campaign_rounds.c.n, campaign_rounds.c.campaign_id, *JOB_COLUMNS)
                    .join(campaign_rounds, campaign_rounds.c.job_id == jobs.c.id)
                    .where(jobs.c.idempotency_key == idempotency_key)
                ).one_or_none()
                if replay is not None:
                    if replay.campaign_id != campaign_id:
                        raise IdempotencyConflict(idempotency_key, replay.id)
                    return Round(campaign_id, int(replay.n), self._job(replay)), False
                other = conn.execute(
                    sa.select(jobs.c.id).where(jobs.c.idempotency_key == idempotency_key)
                ).one_or_none()
                if other is not None:
                    raise IdempotencyConflict(idempotency_key, other.id)
            earlier = self._rounds(conn, campaign_id)
            n = 0
            if earlier:
                last = earlier[-1]
                if last.job.state.value in _ACTIVE:
                    raise RoundConflict(campaign_id, last.n, last.job.state.value)
                done = last.job.state is JobState.SUCCEEDED
                n = last.n + 1 if done else last.n
                earlier = earlier if done else earlier[:-1]
            texts = {
                r.name: str(r.text)
                for r in conn.execute(
                    sa.select(campaign_runs.c.name, campaign_runs.c.text)
                    .where(campaign_runs.c.campaign_id == campaign_id)
                    .order_by(campaign_runs.c.seq)
                ).all()
            }
            spec, inputs = build(texts, earlier)
            spec = json_doc({**spec, "campaign_id": campaign_id, "round": n}, "spec")
            inputs_doc = json_doc(inputs, "inputs")
            if max_active is not None:
                if self.backend == "postgresql":  # one owner's submissions one at a time
                    conn.execute(
                        sa.select(sa.func.pg_advisory_xact_lock(sa.func.hashtext(owner or "")))
                    )
                if self._active(conn, owner) >= max_active:
                    raise QuotaExceeded(owner, max_active)
            job_row = conn.execute(
                sa.insert(jobs)
                .values(
                    id=uuid4().hex, state=JobState.QUEUED.value, spec=spec,
                    idempotency_key=idempotency_key, attempts=0, max_attempts=max_attempts,
                    progress={}, result=None, cancel_requested=False, created_at=now,
                    updated_at=now, version=1, owner=owner, kind=CAMPAIGN_ROUND_KIND,
                    inputs=inputs_doc,
                )  # fmt: skip
                .returning(*JOB_COLUMNS)
            ).one()
            values = {"campaign_id": campaign_id, "n": n, "job_id": job_row.id, "created_at": now}
            stmt = self._dialect_insert(campaign_rounds).values(values)
            stmt = stmt.on_conflict_do_update(
                index_elements=["campaign_id", "n"],
                set_={"job_id": job_row.id, "created_at": now},
            )
            conn.execute(stmt)
            self._bump(conn, campaign_id, now)
        return Round(campaign_id, n, self._job(job_row)), True


