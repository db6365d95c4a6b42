"""Schema 4: what each attempt cost (wall time, environment steps, peak resident memory), the
bytes a method keeps at the end of a job, and each past task's policy drift.

The report's cost columns and Continual World's memory comparison need these; drift separates
"the return collapsed" from "the policy moved". Existing rows get NULL: unknown.

Revision ID: 0004
Revises: 0003
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("attempts", sa.Column("wall_s", sa.Float(), nullable=True))
    op.add_column("attempts", sa.Column("env_steps", sa.Integer(), nullable=True))
    op.add_column("attempts", sa.Column("peak_rss_bytes", sa.BigInteger(), nullable=True))
    op.add_column("jobs", sa.Column("method_bytes", sa.BigInteger(), nullable=True))
    op.create_table(
        "policy_drift",
        sa.Column("id", sa.Integer(), primary_key=True),
        sa.Column("job_id", sa.Integer(), sa.ForeignKey("jobs.id"), nullable=False),
        sa.Column("task_index", sa.Integer(), nullable=False),
        sa.Column("task_id", sa.String(64), nullable=False),
        sa.Column("kl", sa.Float(), nullable=False),
        sa.Column("action_distance", sa.Float(), nullable=False),
        sa.Column("n_states", sa.Integer(), nullable=False),
        sa.UniqueConstraint("job_id", "task_index", name="uq_policy_drift_key"),
    )
    op.execute("UPDATE meta SET value = '4' WHERE key = 'schema_version'")


def downgrade() -> None:
    raise NotImplementedError("lrlbench migrations go forward only; restore the backup instead")
