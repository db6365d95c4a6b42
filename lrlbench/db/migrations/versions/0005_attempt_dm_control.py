"""Schema 5: every attempt also records its dm-control version.

dm-control builds each task's MJCF (PyMJCF, composer), so a different dm-control can compile a
different model and change the physics as much as a different MuJoCo; schema 3 recorded torch,
MuJoCo and numpy only. Existing attempts get NULL: unknown, never today's version.

Revision ID: 0005
Revises: 0004
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("attempts", sa.Column("dm_control_version", sa.String(64), nullable=True))
    op.execute("UPDATE meta SET value = '5' WHERE key = 'schema_version'")


def downgrade() -> None:
    raise NotImplementedError("lrlbench migrations go forward only; restore the backup instead")
