"""`Store`: the one object a process holds on the results database, a thin facade over the
modules that own each concern: `connection` (URL, engine, SQLite, clock, what a database is),
`schema` (create, check, upgrade), `experiments`, `queue` (jobs, claims, leases, fenced writes)
and `results` (what the jobs computed). Create one Store per process (never share one across
fork/spawn); its methods keep the names and signatures the runner calls.

"""

from __future__ import annotations

from typing import Any

from lrlbench.db import experiments, queue, results, schema
from lrlbench.db.connection import Database, database_url, sqlite_file
from lrlbench.db.errors import (
    DatabaseError,
    StoreError,
)


class Store(Database):
    """The results database at `url` (`sqlite:///runs.sqlite`, or a PostgreSQL URL).

    Construction checks the place and the file without writing anything; `init_schema` creates
    the tables. Each method below *is* the function of the module that owns it (a function of
    a `Database` bound as a method), so a call goes straight to the code that does the work.
    """

    # schema: create, check, upgrade, describe
    init_schema = schema.init_schema
    check_version = schema.check_version
    upgrade = schema.upgrade
    info = schema.info

    # experiments
    get_or_create_experiment = experiments.get_or_create_experiment
    find_experiment = experiments.find_experiment
    experiment = experiments.experiment
    experiment_names = experiments.experiment_names

    # the job queue
    add_jobs = queue.add_jobs
    claim_job = queue.claim_job
    heartbeat = queue.heartbeat
    set_checkpoint = queue.set_checkpoint
    finish_job = queue.finish_job
    release_job = queue.release_job
    retry_failed = queue.retry_failed
    start_attempt = queue.start_attempt
    write_evaluations = queue.write_evaluations
    write_train_log = queue.write_train_log
    write_drift = queue.write_drift
    end_attempt = queue.end_attempt
    jobs = queue.jobs
    job = queue.job
    attempts = queue.attempts

    # results
    result_jobs = results.result_jobs
    evaluations = results.evaluations

    def experiment_id(self, name: str) -> int:
        return self.find_experiment(name).id

    def experiment_config(self, experiment_id: int) -> dict[str, Any]:
        return self.experiment(experiment_id).config

    def experiment_hash(self, experiment_id: int) -> str:
        return self.experiment(experiment_id).config_hash

    def latest_experiment(self) -> str | None:
        """The most recently created experiment's name (the CLI's default)."""
        names = self.experiment_names()
        return names[-1] if names else None


def refuse_missing(url: str) -> None:
    """A SQLite file that is not there is refused (DatabaseError), never created: a mistyped
    --db must not leave an empty database behind."""
    path = sqlite_file(url)
    if path is not None and not path.exists():
        raise DatabaseError(f"no database at {path}; results are written by lrlbench run (or "
                            f"pass --db)")


def open_store(db: str, *, create: bool = True, writable: bool | None = None) -> Store:
    """A Store on `db` (a URL or a SQLite file path), its integrity checked (SQLite's
    quick_check) and marked as lrlbench's. create=True makes the schema if the database is
    empty (run); create=False (resume, status, reports) refuses a missing file or an empty
    database instead, so only `run` ever creates one. `writable` (default: `create`) False
    opens a SQLite file read-only, so reading cannot change a byte of it (not even a 0-byte
    file). Errors: one-line StoreError."""
    url = database_url(db)
    if not create:
        refuse_missing(url)
    store = Store(url, read_only=not (create if writable is None else writable))
    try:
        store.check_integrity()
        if create:
            store.init_schema()
            return store
        store.check_version()
        if store.schema_version() is None:
            raise DatabaseError(f"{store.display_url} holds no lrlbench results (no tables yet);"
                                f" results are written by lrlbench run")
        if not store.read_only:
            store.init_schema()  # current: only marks a database made before the marker
    except StoreError:
        store.close()
        raise
    return store
