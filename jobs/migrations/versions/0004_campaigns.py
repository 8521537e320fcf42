"""Rig campaigns: a campaign (its campaign.yaml fields), its logged runs (CSV texts) and its
rounds (each a job of kind ``campaign-round``).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-18
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

from jobs.schema import UTCDateTime

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_SEQ = sa.BigInteger().with_variant(sa.Integer(), "sqlite")


def upgrade() -> None:
    op.create_table(
        "campaigns",
        sa.Column("seq", _SEQ, primary_key=True),
        sa.Column("id", sa.String(32), nullable=False),
        sa.Column("owner", sa.String(255), nullable=True),
        sa.Column("spec", sa.JSON(), nullable=False),
        sa.Column("idempotency_key", sa.String(255), nullable=True),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.Column("updated_at", UTCDateTime, nullable=False),
        sa.Column("version", sa.Integer, nullable=False),
        sa.UniqueConstraint("id", name="uq_campaigns_id"),
        sa.UniqueConstraint("idempotency_key", name="uq_campaigns_idempotency_key"),
    )
    op.create_index("ix_campaigns_owner_seq", "campaigns", ["owner", "seq"])
    op.create_table(
        "campaign_runs",
        sa.Column("seq", _SEQ, primary_key=True),
        sa.Column("campaign_id", sa.String(32), nullable=False),
        sa.Column("name", sa.String(255), nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("rows", sa.Integer, nullable=False),
        sa.Column("text", sa.Text, nullable=False),
        sa.Column("uploaded_at", UTCDateTime, nullable=False),
        sa.UniqueConstraint("campaign_id", "name", name="uq_campaign_runs_name"),
    )
    op.create_table(
        "campaign_rounds",
        sa.Column("campaign_id", sa.String(32), nullable=False),
        sa.Column("n", sa.Integer, nullable=False),
        sa.Column("job_id", sa.String(32), nullable=False),
        sa.Column("created_at", UTCDateTime, nullable=False),
        sa.PrimaryKeyConstraint("campaign_id", "n", name="pk_campaign_rounds"),
    )


def downgrade() -> None:
    op.drop_table("campaign_rounds")
    op.drop_table("campaign_runs")
    op.drop_index("ix_campaigns_owner_seq", table_name="campaigns")
    op.drop_table("campaigns")
