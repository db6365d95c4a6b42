"""The results database: one `Store` per process, short transactions, fenced idempotent writes.

Jobs. A worker claims a job with one atomic `UPDATE … RETURNING` and holds it by a lease that it
extends with `heartbeat`; a job whose lease ran out (its worker died) is claimed again by the next
worker. Every claim increments `jobs.attempt`, the fencing token: each later write names the
attempt it holds and is applied only while the job is `running` under that attempt, so a worker
that was only presumed dead (a "zombie") finds its writes refused and must stop.

Idempotence. Evaluation and train-log rows are inserted with "on conflict do nothing" against
their natural keys, so a batch replayed after a crash (or by the attempt that resumes from a
checkpoint) is stored once; the first copy of a row wins.

Clock. On PostgreSQL, leases and timestamps use the database's clock (`now()` in UTC), so
workers on many hosts agree on when a lease runs out whatever their own clocks say. On SQLite
(one host) the Store's clock is the host's UTC clock. A test may pass its own clock, which then
decides "now" on either backend.

Schema. Alembic migrations (`lrlbench.db.migrate`) create and upgrade the schema, each inside
one locked transaction (BEGIN IMMEDIATE on SQLite, an advisory lock on PostgreSQL), so
concurrent first runs create it once and a failed upgrade leaves the database as it was.

SQLite. WAL, busy_timeout 30 s, foreign keys on, and write transactions begun IMMEDIATE (the
write lock is taken at BEGIN and waited for): a deferred transaction that reads and then writes
fails at once with "database is locked" under concurrency, whatever the timeout. Reads use a
plain BEGIN, so status queries never wait for a writer.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import socket
import sqlite3
import subprocess
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from datetime import UTC, datetime, timedelta
from importlib import metadata
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
from sqlalchemy import (
    ColumnElement,
    Connection,
    DateTime,
    Engine,
    Insert,
    and_,
    create_engine,
    event,
    func,
    insert,
    inspect,
    or_,
    select,
    text,
    update,
)
from sqlalchemy import exc as sa_exc
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import Row, make_url
from sqlalchemy.pool import NullPool

import lrlbench
from lrlbench.db import migrate
from lrlbench.db.models import (
    EVALUATION_KEY,
    JOB_KEY,
    SCHEMA_VERSION,
    TRAIN_LOG_KEY,
    Attempt,
    Base,
    EvalKind,
    Evaluation,
    Experiment,
    Job,
    JobState,
    Meta,
    TrainLog,
)

SQLITE_BUSY_TIMEOUT_MS = 30_000
SQLITE_MIN_VERSION = (3, 35)  # UPDATE … RETURNING
_READ_ONLY = "lrlbench_read_only"  # execution option: begin with a plain (deferred) BEGIN
_INSERTS = {"sqlite": sqlite.insert, "postgresql": postgresql.insert}
_VERSIONED_PACKAGES = ("lrlbench", "torch", "numpy", "mujoco", "dm-control", "sqlalchemy")
_SCHEMA_LOCK = 7_240_518_011  # PostgreSQL advisory-lock key serialising schema changes
SQLNow = datetime | ColumnElement[datetime]


class StoreError(Exception):
    """Base of the store's errors; each message is one line fit for the CLI to print."""


class DatabaseError(StoreError):
    """The database cannot be used: wrong file, unwritable place, or another schema version."""


class ConfigMismatchError(StoreError):
    """An experiment of that name exists with another configuration."""

    def __init__(self, name: str, keys: list[str]) -> None:
        self.name, self.keys = name, keys
        super().__init__(f"experiment {name!r} exists with a different config (differing keys: "
                         f"{', '.join(keys) or 'none at the top level'}); choose another name or "
                         f"force to replace its config (its jobs are kept)")


class UnknownExperimentError(StoreError):
    def __init__(self, name: str, existing: list[str]) -> None:
        self.name, self.existing = name, existing
        super().__init__(f"no experiment named {name!r}; existing: "
                         f"{', '.join(existing) if existing else '(none)'}")


@dataclass(frozen=True)
class JobSpec:
    method: str
    order_id: str
    order: tuple[str, ...]
    seed: int


@dataclass(frozen=True)
class ClaimedJob:
    """What a worker needs to run (or resume, from `checkpoint`) a job; `attempt` fences it."""

    id: int
    method: str
    order_id: str
    order: tuple[str, ...]
    seed: int
    attempt: int
    checkpoint: str | None


@dataclass(frozen=True)
class EvalRow:
    kind: EvalKind
    trained_task_index: int  # i; −1 for initial
    eval_task_index: int  # j
    eval_task_id: str
    global_step: int
    mean_return: float
    std_return: float
    success_rate: float
    n_episodes: int


@dataclass(frozen=True)
class StoredEvaluation(EvalRow):
    job_id: int
    created_at: datetime


@dataclass(frozen=True)
class TrainRow:
    global_step: int
    task_index: int
    metrics: dict[str, float]


@dataclass(frozen=True)
class JobRow:
    id: int
    experiment_id: int
    method: str
    order_id: str
    order: tuple[str, ...]
    seed: int
    state: JobState
    attempt: int
    worker: str | None
    lease_expires_at: datetime | None
    heartbeat_at: datetime | None
    started_at: datetime | None
    finished_at: datetime | None
    task_index: int
    step: int
    steps_per_s: float | None
    checkpoint: str | None
    error: str | None


@dataclass(frozen=True)
class AttemptRow:
    attempt: int
    worker: str
    claimed_at: datetime
    checkpoint: str | None  # what the attempt resumed from; None: from the start


@dataclass(frozen=True)
class Provenance:
    """Where an experiment was created: code revision, package versions, host."""

    git_sha: str | None
    dirty: bool
    versions: dict[str, str]
    host: str

    @classmethod
    def collect(cls) -> Provenance:
        """The running lrlbench's; git fields only when lrlbench is imported from its checkout."""
        root = Path(lrlbench.__file__).resolve().parent.parent
        top = _git(root, "rev-parse", "--show-toplevel")
        in_checkout = top is not None and Path(top).resolve() == root
        sha = _git(root, "rev-parse", "HEAD") if in_checkout else None
        dirty = bool(in_checkout and _git(root, "status", "--porcelain"))
        versions = {"python": platform.python_version()}
        for package in _VERSIONED_PACKAGES:
            try:
                versions[package] = metadata.version(package)
            except metadata.PackageNotFoundError:
                continue
        return cls(sha, dirty, versions, socket.gethostname())


@dataclass(frozen=True)
class ExperimentRow:
    id: int
    name: str
    config: dict[str, Any]
    config_hash: str
    provenance: Provenance
    created_at: datetime


class Store:
    """The results database at `url` (`sqlite:///runs.sqlite`, or a PostgreSQL URL).

    Construction checks the place and the file without writing anything; `init_schema` creates
    the tables. Create one Store per process (never share one across fork/spawn).
    """

    def __init__(self, url: str, *, clock: Callable[[], datetime] | None = None) -> None:
        self._clock = clock
        try:
            parsed = make_url(url)
        except sa_exc.ArgumentError:
            raise DatabaseError(f"{url!r} is not a database URL "
                                f"(e.g. sqlite:///runs.sqlite)") from None
        if parsed.drivername == "postgresql":  # SQLAlchemy would pick psycopg2; ours is psycopg 3
            parsed = parsed.set(drivername="postgresql+psycopg")
        self.url = parsed.render_as_string(hide_password=False)
        url = parsed.render_as_string(hide_password=True)
        if parsed.get_backend_name() not in _INSERTS:
            raise DatabaseError(f"{url}: unsupported database {parsed.get_backend_name()!r} "
                                f"(lrlbench supports sqlite and postgresql)")
        self._path: Path | None = None
        if parsed.get_backend_name() == "sqlite":
            if sqlite3.sqlite_version_info < SQLITE_MIN_VERSION:
                raise DatabaseError(f"{url}: SQLite {sqlite3.sqlite_version} is too old "
                                    f"(lrlbench needs ≥ 3.35 for UPDATE … RETURNING)")
            self._path = _sqlite_file(parsed.database)
            if self._path is not None:
                _check_sqlite_place(url, self._path)
        try:
            # pre_ping: a worker holding a connection for days survives a server restart.
            self._engine = create_engine(parsed, pool_pre_ping=parsed.drivername != "sqlite")
        except ImportError as e:
            hint = " (pip install 'lrlbench[postgres]')" if "postgres" in url else ""
            raise DatabaseError(f"{url}: database driver not installed ({e}){hint}") from None
        self._insert = _INSERTS[self._engine.dialect.name]
        self.backend = self._engine.dialect.name
        if self.backend == "sqlite":
            _configure_sqlite(self._engine)
            self._clock = self._clock or _utcnow
        self._reader = self._engine.execution_options(**{_READ_ONLY: True})
        self._schema_version()  # refuse a foreign or unreadable database now, read-only

    def close(self) -> None:
        """Close pooled connections (SQLite then folds its WAL back into the file)."""
        self._engine.dispose()

    # -- schema -----------------------------------------------------------------------------

    def init_schema(self) -> None:
        """Create the schema in an empty database; no-op on a current one.

        A database of another schema version is refused before anything is written: a newer
        one needs a newer lrlbench, an older one `lrlbench db upgrade`.
        """
        found = self._schema_version()
        if found == SCHEMA_VERSION:
            return
        if found is not None:
            raise self._version_error(found)
        with self._schema_transaction() as conn:
            if _version_in(conn) is None:  # another process may have created it meanwhile
                migrate.upgrade(conn)
                conn.execute(self._insert(Meta).values(
                    key="lrlbench_version", value=lrlbench.__version__,
                ).on_conflict_do_nothing(index_elements=["key"]))

    def check_version(self) -> None:
        """Refuse (DatabaseError) a database of another schema; an empty one passes."""
        found = self._schema_version()
        if found is not None and found != SCHEMA_VERSION:
            raise self._version_error(found)

    def upgrade(self) -> tuple[int | None, int]:
        """Migrate to this lrlbench's schema in one transaction; returns (before, after).

        An SQLite file is first copied to `<file>.schema<N>.bak` (SQLite's online backup), so
        a researcher keeps the old file whatever happens. A newer schema is refused.
        """
        found = self._schema_version()
        if found is not None and found > SCHEMA_VERSION:
            raise self._version_error(found)
        if found == SCHEMA_VERSION:
            return found, found
        if found is not None and self._path is not None:
            backup = self._path.with_name(f"{self._path.name}.schema{found}.bak")
            with sqlite3.connect(self._path) as src, sqlite3.connect(backup) as dst:
                src.backup(dst)
        with self._schema_transaction() as conn:
            migrate.upgrade(conn)
            conn.execute(self._insert(Meta).values(
                key="lrlbench_version", value=lrlbench.__version__,
            ).on_conflict_do_nothing(index_elements=["key"]))
        return found, SCHEMA_VERSION

    def info(self) -> dict[str, str]:
        """What `lrlbench db info` prints: where, which server, which schema, which versions."""
        found = self._schema_version()
        server, revision, experiments, created_by = sqlite3.sqlite_version, None, 0, None
        if self.backend == "postgresql" or found is not None:  # never create a missing file
            with self._reader.begin() as conn:
                if self.backend == "postgresql":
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
            state = f"older: run `lrlbench db upgrade --db {self.display_url}`"
        else:
            state = "newer than this lrlbench: upgrade lrlbench"
        driver = self._engine.dialect.driver
        info = {
            "database": self.display_url,
            "backend": f"{self.backend} {server}",
            "driver": "sqlite3 (Python's)" if driver == "pysqlite" else
                      f"{driver} {_version_of(driver)}",
            "schema": "none" if found is None else str(found),
            "schema of this lrlbench": str(SCHEMA_VERSION),
            "state": state,
            "alembic revision": f"{revision or 'none'} (head {migrate.head_revision()})",
            "created by lrlbench": created_by or "-",
            "experiments": str(experiments),
        }
        for package in ("lrlbench", "sqlalchemy", "alembic", "ray"):
            info[package] = _version_of(package)
        return info

    @property
    def display_url(self) -> str:
        """The URL with any password masked, fit for logs and messages."""
        return make_url(self.url).render_as_string(hide_password=True)

    def _version_error(self, found: int) -> DatabaseError:
        if found > SCHEMA_VERSION:
            return DatabaseError(f"{self.display_url} was written by a newer lrlbench (schema "
                                 f"{found}; this one reads up to {SCHEMA_VERSION}); upgrade "
                                 f"lrlbench")
        return DatabaseError(f"{self.display_url} has schema {found}, older than this "
                             f"lrlbench's {SCHEMA_VERSION}; back it up, then run `lrlbench db "
                             f"upgrade --db {self.display_url}`")

    @contextmanager
    def _schema_transaction(self) -> Iterator[Connection]:
        """A write transaction that only one process at a time may hold for schema changes."""
        with self._engine.begin() as conn:
            if self.backend == "postgresql":
                conn.execute(select(func.pg_advisory_xact_lock(_SCHEMA_LOCK)))
            yield conn

    def _schema_version(self) -> int | None:
        """`meta.schema_version`, or None for an empty database. SQLite files are read through a
        read-only connection, so a refused file keeps its bytes (no WAL switch, no journal)."""
        if self._path is not None and not self._path.exists():
            return None
        engine = self._reader if self._path is None else _read_only_sqlite(self._path)
        what = (f"{self._path} is not a readable SQLite database" if self._path
                else "cannot connect or read")
        url = self.display_url
        try:
            with engine.connect() as conn:
                tables = set(inspect(conn).get_table_names())
                if not tables:
                    return None
                if Meta.__tablename__ not in tables:
                    raise DatabaseError(f"{url}: not an lrlbench database (it has tables "
                                        f"{', '.join(sorted(tables))} but no meta table)")
                value = _version_text(conn)
        except sa_exc.DBAPIError as e:
            raise DatabaseError(f"{url}: {what} ({_one_line(e.orig)})") from None
        finally:
            if engine is not self._reader:
                engine.dispose()
        if value is None or not value.isdigit():
            raise DatabaseError(f"{url}: meta table has no valid schema_version "
                                f"(found {value!r})")
        return int(value)

    def _now(self) -> SQLNow:
        """"Now" for a write: the Store's clock where it has one, else the database's (UTC)."""
        if self._clock is not None:
            return self._clock()
        return func.timezone("UTC", func.now(), type_=DateTime)

    def now(self) -> datetime:
        """The clock leases are measured on (the database's on PostgreSQL), as aware UTC."""
        if self._clock is not None:
            return self._clock()
        with self._reader.begin() as conn:
            return conn.scalar(select(self._now())).replace(tzinfo=UTC)

    def _later(self, now: SQLNow, seconds: float) -> SQLNow:
        if isinstance(now, datetime):
            return now + timedelta(seconds=seconds)
        return now + func.make_interval(0, 0, 0, 0, 0, 0, seconds)

    # -- experiments --------------------------------------------------------------------------

    def get_or_create_experiment(self, name: str, config: dict[str, Any], *, force: bool = False,
                                 config_hash: str | None = None,
                                 provenance: Provenance | None = None) -> int:
        """The id of experiment `name`, created with `config` if new.

        An existing one with another config hash is refused (resuming it would mix results of
        two setups) unless `force`, which replaces its config and keeps its jobs and results.
        The hash defaults to the sha256 of the canonical JSON of `config`; pass your own when
        parts of it (a file path, a lease) must not count. Provenance (default: collected now)
        is recorded at creation only.
        """
        config_json = _canonical_json(config)
        config_hash = config_hash or hashlib.sha256(config_json.encode()).hexdigest()
        prov = provenance or Provenance.collect()
        with self._engine.begin() as conn:
            conn.execute(self._insert(Experiment).values(
                name=name, config_json=config_json, config_hash=config_hash, git_sha=prov.git_sha,
                dirty=prov.dirty, versions_json=json.dumps(prov.versions, sort_keys=True),
                host=prov.host, created_at=self._now(),
            ).on_conflict_do_nothing(index_elements=["name"]))
            row = conn.execute(select(Experiment.id, Experiment.config_json, Experiment.config_hash)
                               .where(Experiment.name == name)).one()
            if row.config_hash != config_hash:
                if not force:
                    raise ConfigMismatchError(name, _differing_keys(json.loads(row.config_json),
                                                                    json.loads(config_json)))
                conn.execute(update(Experiment).where(Experiment.id == row.id)
                             .values(config_json=config_json, config_hash=config_hash))
        return row.id

    def experiment_id(self, name: str) -> int:
        with self._reader.begin() as conn:
            found = conn.scalar(select(Experiment.id).where(Experiment.name == name))
            if found is None:
                raise UnknownExperimentError(name, self._names(conn))
        return found

    def experiment(self, experiment_id: int) -> ExperimentRow:
        """Everything recorded about an experiment, provenance included (for reports)."""
        with self._reader.begin() as conn:
            row = conn.execute(select(*Experiment.__table__.c)
                               .where(Experiment.id == experiment_id)).one_or_none()
        if row is None:
            raise ValueError(f"no experiment with id {experiment_id}")
        prov = Provenance(row.git_sha, row.dirty, json.loads(row.versions_json), row.host)
        return ExperimentRow(row.id, row.name, json.loads(row.config_json), row.config_hash, prov,
                             row.created_at)

    def experiment_config(self, experiment_id: int) -> dict[str, Any]:
        return self.experiment(experiment_id).config

    def experiment_hash(self, experiment_id: int) -> str:
        return self.experiment(experiment_id).config_hash

    def experiment_names(self) -> list[str]:
        """Names in creation order."""
        with self._reader.begin() as conn:
            return self._names(conn)

    def latest_experiment(self) -> str | None:
        """The most recently created experiment's name (the CLI's default)."""
        names = self.experiment_names()
        return names[-1] if names else None

    @staticmethod
    def _names(conn: Connection) -> list[str]:
        return list(conn.scalars(select(Experiment.name).order_by(Experiment.id)))

    # -- jobs -----------------------------------------------------------------------------------

    def add_jobs(self, experiment_id: int, specs: Sequence[JobSpec]) -> int:
        """Add the jobs not there yet (existing ones, whatever their state, are untouched);
        returns how many were added."""
        if not specs:
            return 0
        rows = [{"experiment_id": experiment_id, "method": s.method, "order_id": s.order_id,
                 "order_json": json.dumps(list(s.order)), "seed": s.seed,
                 "state": JobState.PENDING, "attempt": 0, "task_index": 0, "step": 0}
                for s in specs]
        stmt = (self._insert(Job).on_conflict_do_nothing(index_elements=list(JOB_KEY))
                .returning(Job.id))
        with self._engine.begin() as conn:
            return len(conn.execute(stmt, rows).all())

    def claim_job(self, experiment_id: int, worker: str, lease_seconds: float, *,
                  job_id: int | None = None) -> ClaimedJob | None:
        """Take the first job (by id; or job `job_id` only) that is pending or whose lease
        expired, in one statement, and record the attempt in the same transaction.

        The subquery picks a candidate, and the outer WHERE re-checks it, so two workers can
        never both take a job: SQLite serialises writers (BEGIN IMMEDIATE); PostgreSQL locks
        the row and lets other workers skip it (SELECT … FOR UPDATE SKIP LOCKED).
        """
        now = self._now()
        claimable = and_(Job.experiment_id == experiment_id,
                         or_(Job.state == JobState.PENDING,
                             and_(Job.state == JobState.RUNNING, Job.lease_expires_at < now)))
        if job_id is not None:
            claimable = and_(claimable, Job.id == job_id)
        candidate = (select(Job.id).where(claimable).order_by(Job.id).limit(1)
                     .with_for_update(skip_locked=True).scalar_subquery())
        stmt = (update(Job).where(Job.id == candidate, claimable)
                .values(state=JobState.RUNNING, worker=worker, attempt=Job.attempt + 1,
                        lease_expires_at=self._later(now, lease_seconds),
                        heartbeat_at=now, started_at=now, finished_at=None, error=None)
                .returning(Job.id, Job.method, Job.order_id, Job.order_json, Job.seed,
                           Job.attempt, Job.checkpoint))
        with self._engine.begin() as conn:
            row = conn.execute(stmt).one_or_none()
            if row is None:
                return None
            conn.execute(insert(Attempt).values(job_id=row.id, attempt=row.attempt,
                                                worker=worker, claimed_at=now,
                                                checkpoint=row.checkpoint))
        return ClaimedJob(row.id, row.method, row.order_id, tuple(json.loads(row.order_json)),
                          row.seed, row.attempt, row.checkpoint)

    def heartbeat(self, job_id: int, attempt: int, *, task_index: int, step: int,
                  steps_per_s: float, lease_seconds: float) -> bool:
        """Extend the lease and record progress; False: the job was taken over, stop writing."""
        now = self._now()
        return self._fenced_update(job_id, attempt, heartbeat_at=now,
                                   lease_expires_at=self._later(now, lease_seconds),
                                   task_index=task_index, step=step, steps_per_s=steps_per_s)

    def set_checkpoint(self, job_id: int, attempt: int, path: str | Path) -> bool:
        return self._fenced_update(job_id, attempt, checkpoint=str(path),
                                   heartbeat_at=self._now())

    def finish_job(self, job_id: int, attempt: int, *, error: str | None = None) -> bool:
        """Mark the job done, or failed with `error` (message and traceback)."""
        return self._fenced_update(
            job_id, attempt, state=JobState.DONE if error is None else JobState.FAILED,
            error=error, finished_at=self._now(), lease_expires_at=None)

    def release_job(self, job_id: int, attempt: int) -> bool:
        """Put the job back to pending (e.g. on Ctrl-C); its checkpoint stays for the next claim."""
        return self._fenced_update(job_id, attempt, state=JobState.PENDING, worker=None,
                                   lease_expires_at=None)

    def retry_failed(self, experiment_id: int) -> int:
        """Failed jobs back to pending (their last error stays until claimed); returns how many."""
        with self._engine.begin() as conn:
            return conn.execute(update(Job).where(Job.experiment_id == experiment_id,
                                                  Job.state == JobState.FAILED)
                                .values(state=JobState.PENDING, worker=None)).rowcount

    def write_evaluations(self, job_id: int, attempt: int, rows: Sequence[EvalRow]) -> bool:
        """Store one batch in one transaction; False (nothing written) if fenced out."""
        now = self._now()
        values = [{**asdict(r), "job_id": job_id} for r in rows]
        return self._fenced_insert(job_id, attempt, self._insert(Evaluation)
                                   .values(created_at=now)
                                   .on_conflict_do_nothing(index_elements=list(EVALUATION_KEY)),
                                   values, now)

    def write_train_log(self, job_id: int, attempt: int, rows: Sequence[TrainRow]) -> bool:
        """Like `write_evaluations`, for training metrics."""
        values = [{"job_id": job_id, "global_step": r.global_step, "task_index": r.task_index,
                   "metrics_json": json.dumps(r.metrics, sort_keys=True)} for r in rows]
        return self._fenced_insert(job_id, attempt, self._insert(TrainLog)
                                   .on_conflict_do_nothing(index_elements=list(TRAIN_LOG_KEY)),
                                   values, self._now())

    def _fenced_update(self, job_id: int, attempt: int, **values: Any) -> bool:
        with self._engine.begin() as conn:
            return conn.execute(update(Job).where(_held(job_id, attempt)).values(**values)
                                ).rowcount == 1

    def _fenced_insert(self, job_id: int, attempt: int, stmt: Insert,
                       values: list[dict[str, Any]], now: SQLNow) -> bool:
        """Check the job is still ours (touching heartbeat_at locks its row until commit), then
        insert, in one transaction, so a takeover cannot slip between check and write."""
        with self._engine.begin() as conn:
            if conn.execute(update(Job).where(_held(job_id, attempt)).values(heartbeat_at=now)
                            ).rowcount != 1:
                return False
            if values:
                conn.execute(stmt, values)
        return True

    # -- queries ----------------------------------------------------------------------------------

    def jobs(self, experiment_id: int) -> list[JobRow]:
        with self._reader.begin() as conn:
            rows = conn.execute(select(*Job.__table__.c).where(Job.experiment_id == experiment_id)
                                .order_by(Job.id)).all()
        return [_job_row(r) for r in rows]

    def job(self, job_id: int) -> JobRow:
        with self._reader.begin() as conn:
            row = conn.execute(select(*Job.__table__.c).where(Job.id == job_id)).one_or_none()
        if row is None:
            raise ValueError(f"no job with id {job_id}")
        return _job_row(row)

    def attempts(self, job_id: int) -> list[AttemptRow]:
        """Every claim of the job, oldest first."""
        with self._reader.begin() as conn:
            rows = conn.execute(select(Attempt.attempt, Attempt.worker, Attempt.claimed_at,
                                       Attempt.checkpoint).where(Attempt.job_id == job_id)
                                .order_by(Attempt.attempt)).all()
        return [AttemptRow(*r) for r in rows]

    def evaluations(self, *, experiment_id: int | None = None, job_id: int | None = None,
                    kind: EvalKind | None = None) -> list[StoredEvaluation]:
        """Evaluations of one experiment or one job (exactly one of the two), by job then time."""
        if (experiment_id is None) == (job_id is None):
            raise ValueError("pass exactly one of experiment_id and job_id")
        stmt = select(*Evaluation.__table__.c).order_by(Evaluation.job_id, Evaluation.id)
        if job_id is not None:
            stmt = stmt.where(Evaluation.job_id == job_id)
        else:
            stmt = stmt.join(Job, Job.id == Evaluation.job_id).where(
                Job.experiment_id == experiment_id)
        if kind is not None:
            stmt = stmt.where(Evaluation.kind == kind)
        with self._reader.begin() as conn:
            rows = conn.execute(stmt).all()
        return [StoredEvaluation(r.kind, r.trained_task_index, r.eval_task_index, r.eval_task_id,
                                 r.global_step, r.mean_return, r.std_return, r.success_rate,
                                 r.n_episodes, r.job_id, r.created_at) for r in rows]

    def p_matrix(self, job_id: int) -> np.ndarray:
        """(K, K) mean returns p[i, j] from the final evaluations; NaN where not written yet."""
        with self._reader.begin() as conn:
            order_json = conn.scalar(select(Job.order_json).where(Job.id == job_id))
            if order_json is None:
                raise ValueError(f"no job with id {job_id}")
            rows = conn.execute(select(Evaluation.trained_task_index, Evaluation.eval_task_index,
                                       Evaluation.mean_return)
                                .where(Evaluation.job_id == job_id,
                                       Evaluation.kind == EvalKind.FINAL)
                                .order_by(Evaluation.global_step)).all()  # the latest wins
        k = len(json.loads(order_json))
        p = np.full((k, k), np.nan)
        for i, j, mean_return in rows:
            p[i, j] = mean_return
        return p

    def count_rows(self, table: str) -> int:
        if table not in Base.metadata.tables:
            raise ValueError(f"unknown table {table!r}; tables: "
                             f"{', '.join(sorted(Base.metadata.tables))}")
        with self._reader.begin() as conn:
            return conn.scalar(select(func.count()).select_from(Base.metadata.tables[table]))


def _version_text(conn: Connection) -> str | None:
    return conn.scalar(select(Meta.value).where(Meta.key == "schema_version"))


def _version_in(conn: Connection) -> int | None:
    """The schema version seen inside a (locked) transaction; None for an empty database."""
    if Meta.__tablename__ not in inspect(conn).get_table_names():
        return None
    value = _version_text(conn)
    return int(value) if value and value.isdigit() else None


def _version_of(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


def _held(job_id: int, attempt: int) -> ColumnElement[bool]:
    """The fence: the job is still running under the caller's attempt."""
    return and_(Job.id == job_id, Job.attempt == attempt, Job.state == JobState.RUNNING)


def _job_row(r: Row[Any]) -> JobRow:
    return JobRow(r.id, r.experiment_id, r.method, r.order_id, tuple(json.loads(r.order_json)),
                  r.seed, r.state, r.attempt, r.worker, r.lease_expires_at, r.heartbeat_at,
                  r.started_at, r.finished_at, r.task_index, r.step, r.steps_per_s, r.checkpoint,
                  r.error)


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
        read_only = conn.get_execution_options().get(_READ_ONLY, False)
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


def _read_only_sqlite(path: Path) -> Engine:
    """An engine that cannot modify the file at `path` (SQLite's mode=ro)."""
    uri = f"file:{quote(str(path.absolute()))}?mode=ro"
    return create_engine(
        "sqlite://", poolclass=NullPool,
        creator=lambda: sqlite3.connect(uri, uri=True, timeout=SQLITE_BUSY_TIMEOUT_MS / 1000))


def _sqlite_file(database: str | None) -> Path | None:
    """The file of a SQLite URL's database, None for in-memory or URI-style names."""
    if not database or database == ":memory:" or database.startswith("file:"):
        return None
    return Path(database)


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


def _canonical_json(config: dict[str, Any]) -> str:
    """Sorted keys, no whitespace: equal configs give equal text, hence equal hashes."""
    return json.dumps(config, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False)


def _differing_keys(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    missing = object()
    return sorted(k for k in old.keys() | new.keys() if old.get(k, missing) != new.get(k, missing))


def _git(cwd: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True,
                             timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip()


def _one_line(error: BaseException) -> str:
    lines = str(error).strip().splitlines()
    return lines[0] if lines else type(error).__name__


def _utcnow() -> datetime:
    return datetime.now(UTC)
