"""Schema 3: every attempt records what computed it (lrlbench version, git revision and dirty
flag, torch/mujoco/numpy versions, host, CPU model, device, precision).

Jobs run days after their experiment was created (`lrlbench resume`), after the code changed
or on another machine; the experiment's provenance alone cannot say which code made a row.
Existing attempts get NULL in every new column: "unknown", never today's values.

Revision ID: 0003
Revises: 0002
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

COLUMNS = (
    ("lrlbench_version", sa.String(32)),
    ("git_sha", sa.String(40)),
    ("dirty", sa.Boolean()),
    ("torch_version", sa.String(64)),
    ("mujoco_version", sa.String(64)),
    ("numpy_version", sa.String(64)),
    ("host", sa.String(255)),
    ("cpu", sa.String(255)),
    ("device", sa.String(32)),
    ("precision", sa.String(16)),
)


def upgrade() -> None:
    for name, type_ in COLUMNS:
        op.add_column("attempts", sa.Column(name, type_, nullable=True))
    op.execute("UPDATE meta SET value = '3' WHERE key = 'schema_version'")


def downgrade() -> None:
    raise NotImplementedError("lrlbench migrations go forward only; restore the backup instead")
