"""A consistent copy of a SQLite results database, taken while workers may be writing to it.

Copying the file with `cp` misses what is still in its `-wal` and can catch a page half-written;
SQLite's online backup copies one transaction-consistent image instead, read in a single read
transaction that in WAL mode does not block the workers, so a grid of several days can be
published or inspected without being stopped. The copy is a file at rest: checked with
`quick_check`, in rollback-journal mode (one file, readable read-only without a `-shm` beside
it; lrlbench switches it back to WAL when it writes), and renamed into place only when complete,
so an interrupted snapshot never leaves a half-written database where a good one was.
"""

from __future__ import annotations

import sqlite3
from collections import Counter
from contextlib import closing
from pathlib import Path

from lrlbench.db.connection import Database, copy_sqlite, read_only_uri
from lrlbench.db.errors import DatabaseError
from lrlbench.db.models import SCHEMA_VERSION, JobState
from lrlbench.db.schema import version_error


def snapshot(db: Database, dest: Path, *, replace: bool = False) -> Counter[JobState]:
    """Copy the lrlbench database `db` (a SQLite file) to `dest`; returns its jobs per state as
    copied. An existing `dest` is replaced only when asked and only if it is an lrlbench
    database with no `-wal` beside it (SQLite would replay that log onto the new file)."""
    if db.path is None:
        raise DatabaseError(f"{db.display_url}: db snapshot copies a SQLite file; copy a "
                            "PostgreSQL database with pg_dump")
    found = db.schema_version()
    if found is None:
        raise DatabaseError(f"{db.display_url} holds no lrlbench results (no tables yet); "
                            "nothing to copy")
    if found > SCHEMA_VERSION:  # an older one is copied as it is
        raise version_error(db, found)
    _check_destination(db.path, dest, replace=replace)
    copy_sqlite(db.path, dest)
    with closing(sqlite3.connect(read_only_uri(dest), uri=True)) as c:
        return Counter({JobState(state): n for state, n in
                        c.execute("SELECT state, count(*) FROM jobs GROUP BY state")})


def _check_destination(source: Path, dest: Path, *, replace: bool) -> None:
    directory = dest.absolute().parent
    if not directory.is_dir():
        raise DatabaseError(f"{directory} is not a directory; the snapshot goes into a file "
                            "in an existing directory")
    if dest.is_dir():
        raise DatabaseError(f"{dest} is a directory; name the file to write")
    if not dest.exists():
        return
    if dest.samefile(source):
        raise DatabaseError(f"{dest} is the database being copied; name another file")
    if not replace:
        raise DatabaseError(f"{dest} exists; pass --replace to replace it (only an lrlbench "
                            "database is replaced)")
    wal = Path(f"{dest}-wal")
    if wal.exists() and wal.stat().st_size > 0:
        raise DatabaseError(f"{wal} exists: {dest} is open elsewhere or was not closed cleanly; "
                            "close it, or name another file")
    Database(f"sqlite:///{dest}", read_only=True).close()  # DatabaseError: not lrlbench's
