"""Jobs have a kind (tuning or calibration) and may carry large inputs apart from their spec.

Existing jobs are tuning jobs. `inputs` holds what a job's status never needs (a calibration's
recorded runs as CSV texts), so reading a job's status does not decode them.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("jobs", sa.Column("kind", sa.String(32), nullable=False, server_default="tuning"))
    op.add_column("jobs", sa.Column("inputs", sa.JSON(), nullable=True))
    op.create_index("ix_jobs_kind_seq", "jobs", ["kind", "seq"])


def downgrade() -> None:
    op.drop_index("ix_jobs_kind_seq", table_name="jobs")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("inputs")
        batch.drop_column("kind")
