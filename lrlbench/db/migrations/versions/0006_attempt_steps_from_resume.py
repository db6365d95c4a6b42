"""Schema 6: an attempt's `env_steps` counts the steps it took from where it resumed.

Before this schema a worker read the agent's step counter before the checkpoint was restored,
so an attempt that resumed recorded the job's absolute step at its end (an attempt that
resumed at 94,800 and stopped at 181,040 stored 181,040, not 86,240), and a job's summed
steps, hence its steps/s, came out too high. Which stored attempts really resumed (rather than
restarting from scratch after a missing or foreign checkpoint) the database cannot tell, so
every attempt that claimed a checkpoint gets NULL: unknown, never a guess. Attempts that
started from scratch counted from 0 and keep their values.

Revision ID: 0006
Revises: 0005
"""

from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.execute("UPDATE attempts SET env_steps = NULL WHERE checkpoint IS NOT NULL")
    op.execute("UPDATE meta SET value = '6' WHERE key = 'schema_version'")


def downgrade() -> None:
    raise NotImplementedError("lrlbench migrations go forward only; restore the backup instead")
