"""SQLAlchemy table of the job queue (the migrations in `jobs/migrations` create it)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Dialect

VERSION_TABLE = "jobs_alembic_version"
"""Alembic's version table for our migrations; Optuna keeps its own ``alembic_version`` in the
same database, so ours must not use the default name."""

STATES = ("queued", "running", "succeeded", "failed", "cancelled")
KINDS = ("tuning", "calibration", "campaign-round")
"""Job kinds: a tuning job (`tuner.service.run_job`), a calibration job (`jobs.calibration`) and
a campaign round (`jobs.campaign`)."""


class UTCDateTime(sa.TypeDecorator[datetime]):
    """Timezone-aware UTC datetimes on every backend (SQLite stores naive UTC text)."""

    impl = sa.DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime; use timezone-aware UTC")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: Any, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        assert isinstance(value, datetime)
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


JSONDoc = sa.JSON(none_as_null=True)

metadata = sa.MetaData()

jobs = sa.Table(
    "jobs",
    metadata,
    # Insertion order: FIFO claims and newest-first listing (created_at may tie).
    sa.Column("seq", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), primary_key=True),
    sa.Column("id", sa.String(32), nullable=False),
    sa.Column("state", sa.String(16), nullable=False),
    sa.Column("spec", JSONDoc, nullable=False),
    sa.Column("idempotency_key", sa.String(255), nullable=True),
    sa.Column("attempts", sa.Integer, nullable=False),
    sa.Column("max_attempts", sa.Integer, nullable=False),
    sa.Column("lease_owner", sa.String(255), nullable=True),
    sa.Column("lease_token", sa.String(32), nullable=True),
    sa.Column("lease_expires_at", UTCDateTime, nullable=True),
    sa.Column("heartbeat_at", UTCDateTime, nullable=True),
    sa.Column("progress", JSONDoc, nullable=False),
    sa.Column("result", JSONDoc, nullable=True),
    sa.Column("error", sa.Text, nullable=True),
    sa.Column("cancel_requested", sa.Boolean, nullable=False),
    sa.Column("created_at", UTCDateTime, nullable=False),
    sa.Column("started_at", UTCDateTime, nullable=True),
    sa.Column("finished_at", UTCDateTime, nullable=True),
    sa.Column("updated_at", UTCDateTime, nullable=False),
    sa.Column("version", sa.Integer, nullable=False),
    # the submitting tenant (migration 0002); NULL: no auth at submission, or older than owners
    sa.Column("owner", sa.String(255), nullable=True),
    # what the job is (migration 0003): "tuning" (a tuning job spec) or "calibration"; the
    # workers dispatch on it, and each API lists and serves only its own kind
    sa.Column("kind", sa.String(32), nullable=False, server_default="tuning"),
    # large inputs of a job that its status never needs (a calibration's CSV texts by run
    # name); read only by `JobStore.inputs` (migration 0003)
    sa.Column("inputs", JSONDoc, nullable=True),
    sa.UniqueConstraint("id", name="uq_jobs_id"),
    sa.UniqueConstraint("idempotency_key", name="uq_jobs_idempotency_key"),
    sa.CheckConstraint(f"state IN {STATES!r}", name="ck_jobs_state"),
    sa.Index("ix_jobs_state_seq", "state", "seq"),
    sa.Index("ix_jobs_state_lease_expires_at", "state", "lease_expires_at"),
    sa.Index("ix_jobs_owner_seq", "owner", "seq"),
    sa.Index("ix_jobs_kind_seq", "kind", "seq"),
)


# -- campaigns (migration 0004): a rig campaign, its logged runs and its rounds (jobs) ------------

campaigns = sa.Table(
    "campaigns",
    metadata,
    sa.Column("seq", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), primary_key=True),
    sa.Column("id", sa.String(32), nullable=False),
    sa.Column("owner", sa.String(255), nullable=True),
    sa.Column("spec", JSONDoc, nullable=False),
    sa.Column("idempotency_key", sa.String(255), nullable=True),
    sa.Column("created_at", UTCDateTime, nullable=False),
    sa.Column("updated_at", UTCDateTime, nullable=False),
    sa.Column("version", sa.Integer, nullable=False),
    sa.UniqueConstraint("id", name="uq_campaigns_id"),
    sa.UniqueConstraint("idempotency_key", name="uq_campaigns_idempotency_key"),
    sa.Index("ix_campaigns_owner_seq", "owner", "seq"),
)

campaign_runs = sa.Table(
    "campaign_runs",
    metadata,
    sa.Column("seq", sa.BigInteger().with_variant(sa.Integer(), "sqlite"), primary_key=True),
    sa.Column("campaign_id", sa.String(32), nullable=False),
    sa.Column("name", sa.String(255), nullable=False),
    sa.Column("sha256", sa.String(64), nullable=False),
    sa.Column("rows", sa.Integer, nullable=False),
    sa.Column("text", sa.Text, nullable=False),
    sa.Column("uploaded_at", UTCDateTime, nullable=False),
    sa.UniqueConstraint("campaign_id", "name", name="uq_campaign_runs_name"),
)

campaign_rounds = sa.Table(
    "campaign_rounds",
    metadata,
    sa.Column("campaign_id", sa.String(32), nullable=False),
    sa.Column("n", sa.Integer, nullable=False),
    # the round's job (kind campaign-round); a failed or cancelled round started again under
    # its number points to the new job
    sa.Column("job_id", sa.String(32), nullable=False),
    sa.Column("created_at", UTCDateTime, nullable=False),
    sa.PrimaryKeyConstraint("campaign_id", "n", name="pk_campaign_rounds"),
)
