"""Creating, checking and upgrading the schema, and what `lrlbench db info` says.

Alembic migrations (`lrlbench.db.migrate`) create and upgrade the schema, each inside one
locked transaction (BEGIN IMMEDIATE on SQLite, an advisory lock on PostgreSQL), so concurrent
first runs create it once and a failed upgrade leaves the database as it was.
"""

from __future__ import annotations

import sqlite3
from importlib import metadata
from pathlib import Path

from sqlalchemy import Connection, func, inspect, select, text

import lrlbench
from lrlbench.db import migrate
from lrlbench.db.connection import MARKER, Database, copy_sqlite, version_text
from lrlbench.db.errors import DatabaseError
from lrlbench.db.models import SCHEMA_VERSION, Experiment, Meta


def init_schema(db: Database) -> None:
    """Create the schema in an empty database; no-op on a current one.

    A database of another schema version is refused before anything is written: a newer one
    needs a newer lrlbench, an older one `lrlbench db upgrade`.
    """
    found = db.schema_version()
    if found == SCHEMA_VERSION:
        if not db.marked:  # made before lrlbench marked its databases
            with db.schema_transaction() as conn:
                _mark(db, conn)
            db.marked = True
        return
    if found is not None:
        raise version_error(db, found)
    with db.schema_transaction() as conn:
        if _version_in(conn) is None:  # another process may have created it meanwhile
            _migrate(db, conn)


def check_version(db: Database) -> None:
    """Refuse (DatabaseError) a database of another schema; an empty one passes."""
    found = db.schema_version()
    if found is not None and found != SCHEMA_VERSION:
        raise version_error(db, found)


def backup_path(db: Database, schema: int) -> Path | None:
    """Where `upgrade` keeps a SQLite file of schema `schema` before migrating it."""
    return None if db.path is None else db.path.with_name(f"{db.path.name}.schema{schema}.bak")


def upgrade(db: Database) -> tuple[int | None, int]:
    """Migrate to this lrlbench's schema in one transaction; returns (before, after).

    An SQLite file is first copied to `backup_path` (SQLite's online backup), so a researcher
    keeps the old file whatever happens. A newer schema is refused.
    """
    found = db.schema_version()
    if found is not None and found > SCHEMA_VERSION:
        raise version_error(db, found)
    if found is not None:
        _check_recorded(db, found)
    if found == SCHEMA_VERSION:
        return found, found
    backup = None if found is None else backup_path(db, found)
    if backup is not None and db.path is not None:
        copy_sqlite(db.path, backup)
    with db.schema_transaction() as conn:
        _migrate(db, conn)
    return found, SCHEMA_VERSION


def info(db: Database) -> dict[str, str]:
    """Where, which server, which schema, which versions; changes nothing."""
    found = db.schema_version()
    server, revision, experiments, created_by = sqlite3.sqlite_version, None, 0, None
    if db.backend == "postgresql" or found is not None:  # never create a missing file
        with db.reader.begin() as conn:
            if db.backend == "postgresql":
                server = conn.scalar(text("SHOW server_version"))
            if found is not None:
                revision = migrate.current_revision(conn)
                experiments = conn.scalar(select(func.count()).select_from(Experiment))
                created_by = conn.scalar(select(Meta.value)
                                         .where(Meta.key == "lrlbench_version"))
    if found is None:
        state = "empty (created on first run)"
    elif found == SCHEMA_VERSION:
        state = "current"
    elif found < SCHEMA_VERSION:
        state = f"older: run `lrlbench db upgrade --db {db.display_url}`"
    else:
        state = "newer than this lrlbench: upgrade lrlbench"
    driver = db.engine.dialect.driver
    details = {
        "database": db.display_url,
        "backend": f"{db.backend} {server}",
        "driver": "sqlite3 (Python's)" if driver == "pysqlite" else
                  f"{driver} {version_of(driver)}",
        "schema": "none" if found is None else str(found),
        "schema of this lrlbench": str(SCHEMA_VERSION),
        "state": state,
        "alembic revision": f"{revision or 'none'} (head {migrate.head_revision()})",
        "created by lrlbench": created_by or "-",
        "experiments": str(experiments),
    }
    for package in ("lrlbench", "sqlalchemy", "alembic", "ray"):
        details[package] = version_of(package)
    return details


def version_error(db: Database, found: int) -> DatabaseError:
    if found > SCHEMA_VERSION:
        return DatabaseError(f"{db.display_url} was written by a newer lrlbench (schema {found}; "
                             f"this one reads up to {SCHEMA_VERSION}); upgrade lrlbench")
    return DatabaseError(f"{db.display_url} has schema {found}, older than this lrlbench's "
                         f"{SCHEMA_VERSION}; back it up, then run `lrlbench db upgrade --db "
                         f"{db.display_url}`")


def version_of(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


def _migrate(db: Database, conn: Connection) -> None:
    migrate.upgrade(conn)
    conn.execute(db.insert(Meta).values(key="lrlbench_version", value=lrlbench.__version__)
                 .on_conflict_do_nothing(index_elements=["key"]))
    _mark(db, conn)


def _mark(db: Database, conn: Connection) -> None:
    """lrlbench's own row in `meta`: what tells its databases from another application's."""
    conn.execute(db.insert(Meta).values(key=MARKER[0], value=MARKER[1])
                 .on_conflict_do_nothing(index_elements=["key"]))


DATA_ONLY = (6,)
"""Schemas whose migration changed stored values, not tables (6: resumed attempts' steps)."""


def _tables_of(version: int) -> int:
    """The schema whose tables `version` has: the newest at or before it that changed them."""
    return max((v for v in range(1, version + 1) if v not in DATA_ONLY), default=1)


def _check_recorded(db: Database, found: int) -> None:
    """Refuse to upgrade when `meta.schema_version` disagrees with the tables or with Alembic's
    revision (a hand-edited row): migrating from the wrong version would change nothing, or
    break the database."""
    with db.read_only_connection() as conn:
        revision = migrate.current_revision(conn)
        tables = set(inspect(conn).get_table_names())
        columns = ({c["name"] for c in inspect(conn).get_columns("attempts")}
                   if "attempts" in tables else set())
    # Each migration's mark on the tables, newest first; none of them: schema 1.
    marks = ((5, "dm_control_version" in columns),  # the attempts' dm-control version
             (4, "policy_drift" in tables),
             (3, "lrlbench_version" in columns),    # the attempts' provenance
             (2, "attempts" in tables))
    structure = next((version for version, present in marks if present), 1)
    by_alembic = int(revision) if revision and revision.isdigit() else 1
    fits_alembic, fits_meta = (_tables_of(v) == structure for v in (by_alembic, found))
    if found == by_alembic and fits_alembic:
        return
    if fits_meta and not fits_alembic:  # meta and tables agree: the revision row was changed
        wrong = (f"its alembic revision {revision or 'none'} disagrees with its tables and "
                 f"meta.schema_version (schema {found})")
        fix = f"set alembic_version back to {found:04d}"
    else:  # the revision is trusted where it fits the tables (a data-only schema's do both)
        actual = by_alembic if fits_alembic else structure
        wrong = (f"meta.schema_version says {found} but its tables are those of schema {actual}"
                 f" (alembic revision {revision or 'none'})")
        fix = f"set schema_version back to {actual}"
    raise DatabaseError(f"{db.display_url}: {wrong}; it was changed outside lrlbench, so "
                        f"nothing was changed: restore a backup, or {fix}")


def _version_in(conn: Connection) -> int | None:
    """The schema version seen inside a (locked) transaction; None for an empty database."""
    if Meta.__tablename__ not in inspect(conn).get_table_names():
        return None
    value = version_text(conn)
    return int(value) if value and value.isdigit() else None
