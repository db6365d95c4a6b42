"""Where the results database is and how to talk to it: URLs and paths, the engine, SQLite's
settings, the clock, and the read-only check of what a database is before anything touches it.

SQLite. WAL, busy_timeout 30 s, foreign keys on, and write transactions begun IMMEDIATE (the
write lock is taken at BEGIN and waited for): a deferred transaction that reads and then writes
fails at once with "database is locked" under concurrency, whatever the timeout. Reads use a
plain BEGIN (`Database.reader`), so status queries and reports never wait for a writer.

Clock. On PostgreSQL, leases and timestamps use the database's clock (`now()` in UTC), so
workers on many hosts agree on when a lease runs out whatever their own clocks say. On SQLite
(one host) the clock is the host's UTC clock. A test may pass its own clock, which then decides
"now" on either backend.
"""

from __future__ import annotations

import os
import re
import sqlite3
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import closing, contextmanager, suppress
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import quote

from sqlalchemy import (
    ColumnElement,
    Connection,
    DateTime,
    Engine,
    Insert,
    Table,
    create_engine,
    event,
    func,
    inspect,
    select,
)
from sqlalchemy import exc as sa_exc
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import make_url
from sqlalchemy.orm import DeclarativeBase
from sqlalchemy.pool import NullPool

from lrlbench.db.errors import DatabaseError, StoreLostError
from lrlbench.db.models import Meta

SQLITE_BUSY_TIMEOUT_MS = 30_000
SQLITE_MIN_VERSION = (3, 35)  # UPDATE … RETURNING
READ_ONLY = "lrlbench_read_only"  # execution option: begin with a plain (deferred) BEGIN
DATABASE_ID = "database_id"  # the meta key of `Database.database_id`
MARKER = ("application", "lrlbench")  # the meta row that says a database is lrlbench's
TABLES = frozenset({"experiments", "jobs", "evaluations", "train_log"})  # in every schema
SCHEMA_LOCK = 7_240_518_011  # PostgreSQL advisory-lock key serialising schema changes
_INSERTS = {"sqlite": sqlite.insert, "postgresql": postgresql.insert}
SQLNow = datetime | ColumnElement[datetime]


def database_url(db: str) -> str:
    """What `--db` accepts: a SQLAlchemy URL, or else a SQLite file path."""
    return db if "://" in db else f"sqlite:///{db}"


def sqlite_file(url: str) -> Path | None:
    """The file of a SQLite URL, None for in-memory or URI-style names and other backends."""
    try:
        parsed = make_url(url)
    except sa_exc.ArgumentError:
        return None
    database = parsed.database
    if parsed.get_backend_name() != "sqlite" or not database or database == ":memory:" \
            or database.startswith("file:"):
        return None
    return Path(database)


class Database:
    """An engine on the results database at `url` (`sqlite:///runs.sqlite`, or PostgreSQL).

    Construction checks the place and what the file is without writing anything (a foreign or
    unreadable database is refused now). One per process: never share one across fork/spawn.
    """

    def __init__(self, url: str, *, clock: Callable[[], datetime] | None = None,
                 read_only: bool = False) -> None:
        self.clock, self.read_only, self.marked = clock, read_only, False
        try:
            parsed = make_url(url)
        except sa_exc.ArgumentError:
            raise DatabaseError(f"{url!r} is not a database URL "
                                f"(e.g. sqlite:///runs.sqlite)") from None
        if parsed.drivername == "postgresql":  # SQLAlchemy would pick psycopg2; ours is psycopg 3
            parsed = parsed.set(drivername="postgresql+psycopg")
        self.url = parsed.render_as_string(hide_password=False)
        shown = parsed.render_as_string(hide_password=True)
        if parsed.get_backend_name() not in _INSERTS:
            raise DatabaseError(f"{shown}: unsupported database {parsed.get_backend_name()!r} "
                                f"(lrlbench supports sqlite and postgresql)")
        self.path = sqlite_file(self.url)
        if parsed.get_backend_name() == "sqlite":
            if sqlite3.sqlite_version_info < SQLITE_MIN_VERSION:
                raise DatabaseError(f"{shown}: SQLite {sqlite3.sqlite_version} is too old "
                                    f"(lrlbench needs ≥ 3.35 for UPDATE … RETURNING)")
            if self.path is not None:
                _check_sqlite_place(shown, self.path)
        try:
            # pre_ping: a worker holding a connection for days survives a server restart.
            # Read-only SQLite (reports, status): mode=ro, so not even the WAL switch writes.
            self.engine = _read_only_sqlite(self.path) if read_only and self.path else \
                create_engine(parsed, pool_pre_ping=parsed.drivername != "sqlite")
        except ImportError as e:
            hint = " (pip install 'lrlbench[postgres]')" if "postgres" in shown else ""
            raise DatabaseError(f"{shown}: database driver not installed ({e}){hint}") from None
        self.backend = self.engine.dialect.name
        if self.backend == "sqlite":
            if not (read_only and self.path):
                _configure_sqlite(self.engine)
            self.clock = self.clock or _utcnow
        self.reader = self.engine.execution_options(**{READ_ONLY: True})
        self._id: str | None = None
        self.schema_version()  # refuse a foreign or unreadable database now, read-only

    def close(self) -> None:
        """Close pooled connections (SQLite then folds its WAL back into the file)."""
        self.engine.dispose()

    @property
    def display_url(self) -> str:
        """The URL with any password masked, fit for logs and messages."""
        return make_url(self.url).render_as_string(hide_password=True)

    def insert(self, table: type[DeclarativeBase] | Table) -> Insert:
        """An INSERT that supports `on_conflict_do_nothing` on this backend."""
        return _INSERTS[self.backend](table)

    # -- clock ------------------------------------------------------------------------------

    def sql_now(self) -> SQLNow:
        """"Now" for a write: the clock where there is one, else the database's (UTC)."""
        if self.clock is not None:
            return self.clock()
        return func.timezone("UTC", func.now(), type_=DateTime)

    def now(self) -> datetime:
        """The clock leases are measured on (the database's on PostgreSQL), as aware UTC."""
        if self.clock is not None:
            return self.clock()
        with self.reader.begin() as conn:
            return conn.scalar(select(self.sql_now())).replace(tzinfo=UTC)

    @staticmethod
    def later(now: SQLNow, seconds: float) -> SQLNow:
        if isinstance(now, datetime):
            return now + timedelta(seconds=seconds)
        return now + func.make_interval(0, 0, 0, 0, 0, 0, seconds)

    # -- what the database is ---------------------------------------------------------------

    def database_id(self) -> str:
        """The database's own identifier (the `meta` row `database_id`, made on first use), not
        its path or URL: what a checkpoint says it belongs to, however the database is reached
        or wherever it was copied to."""
        if self._id is None:
            with self.reader.begin() as conn:
                self._id = conn.scalar(select(Meta.value).where(Meta.key == DATABASE_ID))
        if self._id is None:
            with self.engine.begin() as conn:
                conn.execute(self.insert(Meta).values(key=DATABASE_ID, value=uuid.uuid4().hex)
                             .on_conflict_do_nothing(index_elements=["key"]))
                self._id = conn.scalar(select(Meta.value).where(Meta.key == DATABASE_ID))
        if self._id is None or not re.fullmatch("[0-9a-f]{32}", self._id):
            raise DatabaseError(f"{self.display_url}: meta row {DATABASE_ID} is not an lrlbench "
                                f"database id (found {self._id!r})")
        return self._id

    def pin(self) -> Fingerprint:
        """What this database is now (its id, and for SQLite the file's device and inode), for
        `check_same` to tell later whether it is still the one an experiment runs in."""
        return Fingerprint(self.database_id(), _file_key(self.path) if self.path else None)

    def check_same(self, pinned: Fingerprint) -> None:
        """Raise StoreLostError when the database was deleted, replaced (another file at the
        path, or another database behind the URL) or can no longer be read. Reads a SQLite
        file read-only, so a deleted one is never created again."""
        where = self.display_url
        if self.path is not None:
            try:
                key = _file_key(self.path)
            except FileNotFoundError:
                raise StoreLostError(f"the database file {self.path} was deleted while the "
                                     "experiment ran") from None
            if key != pinned.file:
                raise StoreLostError(f"the database file {self.path} was replaced by another "
                                     "file while the experiment ran")
            for file in (self.path, *(Path(f"{self.path}{s}") for s in ("-wal", "-shm"))):
                # Before reading: SQLite maps -shm, and an immutable one raises SIGBUS.
                if file.exists() and not os.access(file, os.R_OK | os.W_OK):
                    raise StoreLostError(f"the database file {file} became read-only or "
                                         "immutable while the experiment ran")
        try:
            with self.read_only_connection() as conn:
                found = conn.scalar(select(Meta.value).where(Meta.key == DATABASE_ID))
        except sa_exc.DBAPIError as e:
            if self.path is None and isinstance(e, sa_exc.OperationalError):
                return  # a server briefly unreachable; the lease and fencing cover it
            raise StoreLostError(f"{where} cannot be read any more ({one_line(e.orig)})"
                                 ) from None
        if found != pinned.database_id:
            raise StoreLostError(f"{where} is no longer the database the experiment started in "
                                 f"(database id {pinned.database_id}, now {found})")

    def check_integrity(self) -> None:
        """SQLite's `PRAGMA quick_check`, read-only: a damaged file is refused before anything
        reads or writes it (about 0.1 s per 100 MB; run by the commands that open it)."""
        if self.path is None or not self.path.exists():
            return
        try:
            with self.read_only_connection() as conn:
                problems = [r[0] for r in conn.exec_driver_sql("PRAGMA quick_check(3)")]
        except sa_exc.DBAPIError as e:
            problems = [one_line(e.orig)]
        if problems != ["ok"]:
            first = " ".join(problems[0].replace("*** in database main ***", "").split())
            raise DatabaseError(f"{self.display_url} is damaged ({first}); restore it "
                                "from a backup (`sqlite3 FILE .recover` may save its rows)")

    @contextmanager
    def read_only_connection(self) -> Iterator[Connection]:
        """A connection that cannot change the database: a SQLite file opened mode=ro (no WAL
        switch, a missing file never created), else the reader."""
        engine = self.reader if self.path is None else _read_only_sqlite(self.path)
        try:
            with engine.connect() as conn:
                yield conn
        finally:
            if engine is not self.reader:
                engine.dispose()

    @contextmanager
    def schema_transaction(self) -> Iterator[Connection]:
        """A write transaction that only one process at a time may hold for schema changes."""
        with self.engine.begin() as conn:
            if self.backend == "postgresql":
                conn.execute(select(func.pg_advisory_xact_lock(SCHEMA_LOCK)))
            yield conn

    def schema_version(self) -> int | None:
        """`meta.schema_version`, or None for an empty database. SQLite files are read through a
        read-only connection, so a refused file keeps its bytes (no WAL switch, no journal)."""
        if self.path is not None and not self.path.exists():
            return None
        what = (f"{self.path} is not a readable SQLite database" if self.path
                else "cannot connect or read")
        url = self.display_url
        try:
            with self.read_only_connection() as conn:
                tables = set(inspect(conn).get_table_names())
                if not tables:
                    return None
                if Meta.__tablename__ not in tables:
                    raise DatabaseError(f"{url}: not an lrlbench database (it has tables "
                                        f"{', '.join(sorted(tables))} but no meta table)")
                value = version_text(conn)
                marker = conn.scalar(select(Meta.value).where(Meta.key == MARKER[0]))
        except sa_exc.DBAPIError as e:
            raise DatabaseError(f"{url}: {what} ({one_line(e.orig)})") from None
        self.marked = marker == MARKER[1]
        missing = sorted(TABLES - tables)
        if not self.marked and (marker is not None or missing):  # older ones have no marker
            why = (f"its meta table names application {marker!r}" if marker is not None
                   else f"it has a meta table but no {missing[0]} table")
            raise DatabaseError(f"{url}: not an lrlbench database ({why})")
        if value is None or not value.isdigit():
            raise DatabaseError(f"{url}: meta table has no valid schema_version "
                                f"(found {value!r})")
        return int(value)


@dataclass(frozen=True)
class Fingerprint:
    """What a database is, as `Database.pin` saw it: its id, and its file's (device, inode)."""

    database_id: str
    file: tuple[int, int] | None


def _file_key(path: Path) -> tuple[int, int]:
    st = os.stat(path)
    return st.st_dev, st.st_ino


def version_text(conn: Connection) -> str | None:
    """`meta.schema_version` as stored."""
    return conn.scalar(select(Meta.value).where(Meta.key == "schema_version"))


def _configure_sqlite(engine: Engine) -> None:
    """Per connection: WAL (readers never block the writer), a 30 s wait for the write lock,
    enforced foreign keys, and SQLAlchemy rather than pysqlite emitting BEGIN."""

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: sqlite3.Connection, _record: object) -> None:
        dbapi_connection.isolation_level = None  # pysqlite: emit no BEGIN of its own
        for pragma in (f"busy_timeout={SQLITE_BUSY_TIMEOUT_MS}", "foreign_keys=ON"):
            dbapi_connection.execute(f"PRAGMA {pragma}")
        _switch_to_wal(dbapi_connection)

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        read_only = conn.get_execution_options().get(READ_ONLY, False)
        conn.exec_driver_sql("BEGIN" if read_only else "BEGIN IMMEDIATE")


def _switch_to_wal(connection: sqlite3.Connection) -> None:
    """PRAGMA journal_mode=WAL, waiting out "database is locked" as busy_timeout would: a CI run
    of the 4-process race on a new file once failed with an unhandled "database is locked",
    and switching the journal mode is the one statement here that runs outside BEGIN
    IMMEDIATE's wait (cause not reproduced; this removes the candidate)."""
    deadline = time.monotonic() + SQLITE_BUSY_TIMEOUT_MS / 1000
    while True:
        try:
            connection.execute("PRAGMA journal_mode=WAL")
            return
        except sqlite3.OperationalError as e:
            if "locked" not in str(e) or time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def read_only_uri(path: Path) -> str:
    """The URI that opens the SQLite file at `path` read-only (`sqlite3.connect(…, uri=True)`)."""
    return f"file:{quote(str(path.absolute()))}?mode=ro"


def _read_only_sqlite(path: Path) -> Engine:
    """An engine that cannot modify the file at `path` (SQLite's mode=ro)."""
    uri = read_only_uri(path)
    return create_engine(
        "sqlite://", poolclass=NullPool,
        creator=lambda: sqlite3.connect(uri, uri=True, timeout=SQLITE_BUSY_TIMEOUT_MS / 1000))


def copy_sqlite(source: Path, dest: Path) -> None:
    """Copy the SQLite file `source` to `dest` with the online backup (read-only on `source`),
    checked and in rollback-journal mode; `dest` appears, or is replaced, all at once."""
    partial = dest.with_name(f".{dest.name}.{os.getpid()}.partial")
    try:
        with closing(sqlite3.connect(read_only_uri(source), uri=True,
                                     timeout=SQLITE_BUSY_TIMEOUT_MS / 1000)) as src, \
                closing(sqlite3.connect(partial)) as dst:
            src.backup(dst)
            dst.execute("PRAGMA journal_mode=DELETE")
            problems = [row[0] for row in dst.execute("PRAGMA quick_check(3)")]
        if problems != ["ok"]:
            raise DatabaseError(f"the copy of {source} failed its check ({problems[0]}); "
                                f"{dest} was not written")
        os.replace(partial, dest)
    except (sqlite3.Error, OSError) as e:
        raise DatabaseError(f"copying {source} to {dest} failed ({one_line(e)}); {dest} was "
                            "not written") from None
    finally:
        for leftover in (partial, *(Path(f"{partial}{s}") for s in ("-journal", "-wal", "-shm"))):
            with suppress(FileNotFoundError):
                leftover.unlink()


def _check_sqlite_place(url: str, path: Path) -> None:
    """SQLite needs a writable directory (it creates -wal and -shm files beside the database)."""
    directory = path.absolute().parent
    if path.is_dir():
        raise DatabaseError(f"{url}: {path} is a directory, not a database file")
    if not directory.is_dir():
        problem = "is not a directory" if directory.exists() else "does not exist"
        raise DatabaseError(f"{url}: {directory} {problem}")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise DatabaseError(f"{url}: directory {directory} is not writable (SQLite creates "
                            f"{path.name}-wal and {path.name}-shm there)")
    if path.exists() and not os.access(path, os.R_OK | os.W_OK):
        raise DatabaseError(f"{url}: {path} is not readable and writable")


def one_line(error: BaseException | Any) -> str:
    """A driver error's first line (its type's name if it says nothing): what a user sees."""
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


def _utcnow() -> datetime:
    return datetime.now(UTC)
