"""Request ids and followers.

``request_id``: a client-chosen id per submission, unique per tenant, so a retried submit returns its first job.
``follows``: the in-flight job an identical submission waits for instead of training again.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-12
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
    # Nullable and without a default: existing jobs had no request id, and NULLs never collide in the index.
    op.add_column("jobs", sa.Column("request_id", sa.String(128), nullable=True))
    op.create_index("ix_jobs_tenant_request_id", "jobs", ["tenant", "request_id"], unique=True)
    op.add_column("jobs", sa.Column("follows", sa.String(40), nullable=True))
    op.create_index("ix_jobs_follows", "jobs", ["follows"])


def downgrade() -> None:
    op.drop_index("ix_jobs_follows", table_name="jobs")
    op.drop_index("ix_jobs_tenant_request_id", table_name="jobs")
    # Batch mode: SQLite rebuilds the table where it cannot drop a column in place.
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("follows")
        batch.drop_column("request_id")
