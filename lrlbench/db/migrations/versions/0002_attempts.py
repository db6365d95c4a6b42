"""Schema 2: an `attempts` row for every claim of a job (worker, time, checkpoint resumed).

With jobs moving between processes and cluster nodes (crashes, Ray retries, `lrlbench resume`),
`jobs.started_at` and `jobs.worker` only show the latest claim; this keeps them all.
Existing jobs get no history rows (it was not recorded).

Revision ID: 0002
Revises: 0001
"""

import sqlalchemy as sa
from alembic import op

from lrlbench.db.models import UTCDateTime

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "attempts",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("job_id", sa.Integer(), sa.ForeignKey("jobs.id"), nullable=False),
        sa.Column("attempt", sa.Integer(), nullable=False),
        sa.Column("worker", sa.String(255), nullable=False),
        sa.Column("claimed_at", UTCDateTime(), nullable=False),
        sa.Column("checkpoint", sa.Text(), nullable=True),
        sa.UniqueConstraint("job_id", "attempt", name="uq_attempts_key"),
    )
    op.execute("UPDATE meta SET value = '2' WHERE key = 'schema_version'")


def downgrade() -> None:
    raise NotImplementedError("lrlbench migrations go forward only; restore the backup instead")
