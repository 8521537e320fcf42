"""Jobs record their owner (the submitting tenant).

Jobs from before this revision get NULL: with auth on, only admins see them.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("jobs", sa.Column("owner", sa.String(255), nullable=True))
    op.create_index("ix_jobs_owner_seq", "jobs", ["owner", "seq"])


def downgrade() -> None:
    op.drop_index("ix_jobs_owner_seq", table_name="jobs")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("owner")
