"""Schema migrations with Alembic, run on a connection the Store has opened and locked.

Revision "000N" is schema N, and every revision records `meta.schema_version`, so the cheap
integer check in `Store` and Alembic's own `alembic_version` always agree. To change the
schema: edit `models.py`, add `migrations/versions/000N_<what>.py` (copy the latest one), bump
`SCHEMA_VERSION`; `tests/test_db.py` fails until the migrations build exactly the models.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, inspect

MIGRATIONS = Path(__file__).with_name("migrations")
LEGACY_REVISION = "0001"  # schema 1 was written without alembic_version before migrations


def _config(connection: Connection) -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["connection"] = connection
    return config


def head_revision() -> str:
    head = ScriptDirectory(str(MIGRATIONS)).get_current_head()
    assert head is not None, f"no migrations in {MIGRATIONS}"
    return head


def current_revision(connection: Connection) -> str | None:
    return MigrationContext.configure(connection).get_current_revision()


def upgrade(connection: Connection, revision: str = "head") -> None:
    """Migrate to `revision` inside the caller's transaction (empty database: create it all).
    A schema-1 database from before migrations existed is stamped as revision 0001 first."""
    tables = set(inspect(connection).get_table_names())
    config = _config(connection)
    if tables and "alembic_version" not in tables:
        command.stamp(config, LEGACY_REVISION)
    command.upgrade(config, revision)
