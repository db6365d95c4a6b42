"""The results database on SQLite and on a real PostgreSQL server (the same tests, parametrised
on the URL): schema guard rails and migrations, idempotent writes, leases and fencing, and
several processes claiming jobs at once."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
import re
import sqlite3
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import replace
from datetime import UTC, datetime, timedelta
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from conftest import dump
from sqlalchemy import create_engine, inspect, text
from sqlalchemy import exc as sa_exc

import lrlbench
from lrlbench.db import (
    SCHEMA_VERSION,
    AttemptProvenance,
    ConfigMismatchError,
    DatabaseError,
    EvalKind,
    EvalRow,
    JobSpec,
    JobState,
    Provenance,
    Store,
    TrainRow,
    UnknownExperimentError,
    migrate,
    results,
)
from lrlbench.db.models import Base
from lrlbench.db.provenance import mixture_note

PROV = Provenance("0" * 40, False, {"lrlbench": "test"}, "testhost")
ORDER = ("T0", "T1", "T2")
LEASE = 60.0


class Clock:
    """A settable UTC clock, so a test can move one worker past another's lease."""

    def __init__(self) -> None:
        self.now = datetime(2025, 1, 1, tzinfo=UTC)

    def __call__(self) -> datetime:
        return self.now


def sqlite_url(path: Path) -> str:
    return f"sqlite:///{path}"


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def specs(n: int, method: str = "sac") -> list[JobSpec]:
    return [JobSpec(method, "forward", ORDER, seed) for seed in range(n)]


def final_row(i: int, j: int, mean_return: float, step: int = 100) -> EvalRow:
    return EvalRow(EvalKind.FINAL, i, j, ORDER[j], step, mean_return, 1.0, 0.5, 5)


def all_finals(value: float = 1.0) -> list[EvalRow]:
    """The K×K final evaluations a job must have stored to be marked done."""
    return [final_row(i, j, value) for i in range(len(ORDER)) for j in range(len(ORDER))]


@pytest.fixture
def db_path(tmp_path: Path) -> Path:
    return tmp_path / "runs.sqlite"


@pytest.fixture
def store(db_url: str) -> Iterator[Store]:
    s = Store(db_url)
    s.init_schema()
    yield s
    s.close()


def count(url: str, table: str) -> int:
    """Rows in a table, read without the Store."""
    return len(dump(url)[table])


def assert_one_line_error(excinfo: pytest.ExceptionInfo[DatabaseError], *needles: str) -> None:
    message = str(excinfo.value)
    assert "\n" not in message
    for needle in needles:
        assert needle in message


# -- schema --------------------------------------------------------------------------------------

TABLES = {"meta", "experiments", "jobs", "evaluations", "train_log", "attempts"}


def test_schema_created_once_and_reinit_is_a_noop(db_url: str) -> None:
    first = Store(db_url)
    first.init_schema()
    assert {t: count(db_url, t) for t in TABLES} == {
        "meta": 3, "experiments": 0, "jobs": 0, "evaluations": 0, "train_log": 0, "attempts": 0}
    first.close()
    before = dump(db_url)
    assert dict(before["meta"]) == {"schema_version": str(SCHEMA_VERSION),
                                    "lrlbench_version": lrlbench.__version__,
                                    "application": "lrlbench"}
    assert before["alembic_version"] == [(migrate.head_revision(),)]
    again = Store(db_url)
    again.init_schema()
    again.close()
    assert dump(db_url) == before


def test_sqlite_file_in_wal_mode_and_reinit_leaves_its_bytes(db_path: Path) -> None:
    Store(sqlite_url(db_path)).init_schema()
    with sqlite3.connect(db_path) as conn:
        assert conn.execute("PRAGMA journal_mode").fetchone() == ("wal",)
    before = file_hash(db_path)
    Store(sqlite_url(db_path)).init_schema()
    assert file_hash(db_path) == before


def test_migrations_build_exactly_the_models(db_url: str) -> None:
    """A new column in models.py without its migration (or the reverse) fails here."""
    Store(db_url).init_schema()
    engine = create_engine(db_url)
    with engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
    engine.dispose()


def set_schema_version(url: str, version: int) -> None:
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE meta SET value = :v WHERE key = 'schema_version'"),
                     {"v": str(version)})
    engine.dispose()


@pytest.mark.parametrize(("version", "needle"), [
    (99, f"written by a newer lrlbench (schema 99; this one reads up to {SCHEMA_VERSION}); "
         "upgrade lrlbench"),
    (1, f"has schema 1, older than this lrlbench's {SCHEMA_VERSION}; back it up, then run "
        "`lrlbench db upgrade --db "),
])
def test_other_schema_version_refused_untouched(db_url: str, version: int, needle: str) -> None:
    Store(db_url).init_schema()
    set_schema_version(db_url, version)
    before = dump(db_url)
    with pytest.raises(DatabaseError) as excinfo:
        Store(db_url).init_schema()
    assert_one_line_error(excinfo, needle)
    with pytest.raises(DatabaseError):
        Store(db_url).check_version()  # what `lrlbench report` asks
    if version > SCHEMA_VERSION:
        with pytest.raises(DatabaseError, match="newer lrlbench"):
            Store(db_url).upgrade()
    assert dump(db_url) == before


def schema_1_database(url: str, *, legacy: bool) -> dict[str, list[tuple]]:
    """A database as lrlbench wrote it at schema 1 (legacy: before migrations existed, so
    without alembic_version), holding one experiment with a job and its results."""
    engine = create_engine(url)
    with engine.begin() as conn:
        migrate.upgrade(conn, "0001")
        if legacy:
            conn.execute(text("DROP TABLE alembic_version"))
        conn.execute(text("INSERT INTO meta VALUES ('lrlbench_version', '0.1.0')"))
        conn.execute(text(
            "INSERT INTO experiments (id, name, config_json, config_hash, git_sha, dirty, "
            "versions_json, host, created_at) VALUES (1, 'old', '{}', 'h', NULL, false, '{}', "
            "'host', '2025-01-01 00:00:00')"))
        conn.execute(text(
            "INSERT INTO jobs (id, experiment_id, method, order_id, order_json, seed, state, "
            "attempt, task_index, step, checkpoint, lease_expires_at) VALUES (1, 1, 'sac', "
            "'forward', "
            "'[\"T0\", \"T1\", \"T2\"]', 0, 'running', 1, 1, 640, 'ckpt/job1.pt', "
            "'2025-01-01 00:10:00')"))
        conn.execute(text(
            "INSERT INTO evaluations (job_id, kind, trained_task_index, eval_task_index, "
            "eval_task_id, global_step, mean_return, std_return, success_rate, n_episodes, "
            "created_at) VALUES (1, 'final', 0, 0, 'T0', 320, 12.5, 1.0, 0.4, 5, "
            "'2025-01-01 00:00:01')"))
    engine.dispose()
    return dump(url)


@pytest.mark.parametrize("legacy", [False, True], ids=["alembic", "pre-alembic"])
def test_older_schema_refused_until_upgraded_keeping_its_data(db_url: str, legacy: bool) -> None:
    old = schema_1_database(db_url, legacy=legacy)
    with pytest.raises(DatabaseError, match=r"run `lrlbench db upgrade --db "):
        Store(db_url).init_schema()
    assert dump(db_url) == old

    store = Store(db_url)
    assert store.upgrade() == (1, SCHEMA_VERSION)
    assert store.upgrade() == (SCHEMA_VERSION, SCHEMA_VERSION)
    store.init_schema()  # accepted now
    new = dump(db_url)
    skip = ("meta", "alembic_version", "jobs")
    assert {t: rows for t, rows in new.items() if t in old and t not in skip} \
        == {t: rows for t, rows in old.items() if t not in skip}
    # jobs keep every value; schema 4 appends method_bytes, unknown (NULL) for old jobs.
    assert [row[:-1] for row in new["jobs"]] == old["jobs"]
    assert {row[-1] for row in new["jobs"]} == {None}
    assert dict(new["meta"]) == {"schema_version": str(SCHEMA_VERSION), "lrlbench_version": "0.1.0",
                                 "application": "lrlbench"}  # the upgrade marks it as lrlbench's
    assert new["alembic_version"] == [(migrate.head_revision(),)] and new["attempts"] == []
    np.testing.assert_array_equal(results.final_matrices(store, 1)[1][0], [12.5, np.nan, np.nan])
    # The upgraded database works: the old job is claimed (its lease long expired) and resumes.
    job = store.claim_job(1, "w", LEASE)
    assert job is not None and (job.attempt, job.checkpoint) == (2, "ckpt/job1.pt")
    assert [(a.attempt, a.worker, a.checkpoint) for a in store.attempts(job.id)] == [
        (2, "w", "ckpt/job1.pt")]
    if db_url.startswith("sqlite"):
        backup = Path(db_url.removeprefix("sqlite:///") + ".schema1.bak")
        assert dump(sqlite_url(backup)) == old


def test_db_commands(db_url: str) -> None:
    """`lrlbench db info` changes nothing and names the state; `db upgrade` migrates."""
    schema_1_database(db_url, legacy=False)
    before = dump(db_url)
    info = subprocess.run([sys.executable, "-m", "lrlbench", "db", "info", "--db", db_url],
                          capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})
    assert info.returncode == 0, info.stderr
    assert "older: run `lrlbench db upgrade" in info.stdout
    assert f"0001 (head {migrate.head_revision()})" in info.stdout
    assert dump(db_url) == before
    refused = subprocess.run([sys.executable, "-m", "lrlbench", "status", "--db", db_url],
                             capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})
    assert refused.returncode == 2 and "lrlbench db upgrade --db" in refused.stderr
    assert dump(db_url) == before
    up = subprocess.run([sys.executable, "-m", "lrlbench", "db", "upgrade", "--db", db_url],
                        capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})
    assert up.returncode == 0 and f"upgraded from schema 1 to {SCHEMA_VERSION}" in up.stdout
    assert Store(db_url).info()["state"] == "current"


def db(*args: str) -> subprocess.CompletedProcess[str]:
    """`lrlbench db ARGS` in a fresh process, as a user runs it."""
    return subprocess.run([sys.executable, "-m", "lrlbench", "db", *args],
                          capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})


def test_db_commands_never_create_or_touch(tmp_path: Path) -> None:
    """`db upgrade` and `db info` on a mistyped path create nothing; `db upgrade` of an
    empty file has nothing to migrate; `db info` of a current file leaves it byte-identical
    (read-only: not even SQLite's WAL files appear)."""
    missing = tmp_path / "typo.sqlite"
    for command in ("upgrade", "info"):
        result = db(command, "--db", str(missing))
        assert result.returncode == 2 and result.stderr.strip().endswith(
            f"no database at {missing}; results are written by lrlbench run (or pass --db)")
        assert not missing.exists()
    empty = tmp_path / "empty.sqlite"
    sqlite3.connect(empty).close()
    result = db("upgrade", "--db", str(empty))
    assert result.returncode == 2 and "holds no lrlbench results" in result.stderr
    assert empty.stat().st_size == 0
    current = tmp_path / "runs.sqlite"
    Store(sqlite_url(current)).init_schema()
    files, before = sorted(tmp_path.iterdir()), file_hash(current)
    result = db("info", "--db", str(current))
    assert result.returncode == 0 and "current" in result.stdout, result.stderr
    assert sorted(tmp_path.iterdir()) == files and file_hash(current) == before


def test_snapshot_is_consistent_while_a_writer_works(db_path: Path, tmp_path: Path) -> None:
    """`db snapshot` has what is committed but still only in the -wal (a copy of the file alone
    loses it), leaves out an open transaction without waiting for it, changes no byte of the
    source, and writes one file at rest that lrlbench opens as the same results."""
    store = Store(sqlite_url(db_path))
    store.init_schema()
    eid = store.get_or_create_experiment("e", {"lr": 3e-4}, provenance=PROV)
    store.add_jobs(eid, specs(3))
    assert store.claim_job(eid, "w", LEASE) is not None
    source_id = store.database_id()  # what a checkpoint names: the copy keeps it
    committed = dump(sqlite_url(db_path))
    writer = sqlite3.connect(db_path, isolation_level=None)
    writer.execute("BEGIN IMMEDIATE")
    writer.execute("UPDATE jobs SET step = 999")  # not committed when the snapshot runs
    wal = Path(f"{db_path}-wal")
    assert wal.stat().st_size > 0  # the committed rows are (partly) in the WAL only
    file_only = tmp_path / "file-only.sqlite"
    file_only.write_bytes(db_path.read_bytes())
    assert dump(sqlite_url(file_only)) != committed  # what `cp` of the file alone would keep
    before = file_hash(db_path)
    dest = tmp_path / "published" / "copy.sqlite"
    dest.parent.mkdir()
    result = db("snapshot", str(dest), "--db", str(db_path))
    writer.execute("ROLLBACK")
    writer.close()
    assert result.returncode == 0, result.stderr
    assert "2 pending, 1 running; the 1 running are copied as running" in result.stdout
    assert file_hash(db_path) == before
    assert sorted(p.name for p in dest.parent.iterdir()) == ["copy.sqlite"]
    assert dest.read_bytes()[18:20] == b"\x01\x01"  # rollback journal: one file, no -wal
    assert dump(sqlite_url(dest)) == committed
    copied = Store(sqlite_url(dest), read_only=True)
    assert copied.database_id() == source_id
    assert [j.state for j in copied.jobs(eid)] == [JobState.RUNNING, JobState.PENDING,
                                                   JobState.PENDING]
    copied.close()
    store.close()


def test_snapshot_refusals_leave_every_file_as_it_was(db_path: Path, tmp_path: Path) -> None:
    """Each refusal is one line and exit 2, before any byte is written: an existing file unless
    --replace, and even then only an lrlbench database with no -wal of its own; the source
    itself; a missing directory; a newer schema. --replace of an lrlbench database works."""
    store = Store(sqlite_url(db_path))
    store.init_schema()
    store.add_jobs(store.get_or_create_experiment("e", {}, provenance=PROV), specs(2))
    store.close()
    older = tmp_path / "older.sqlite"
    assert db("snapshot", str(older), "--db", str(db_path)).returncode == 0
    store = Store(sqlite_url(db_path))
    store.add_jobs(store.experiment_id("e"), specs(3))
    store.close()
    text_file = tmp_path / "notes.sqlite"
    text_file.write_text("not a database\n")
    stale = tmp_path / "stale.sqlite"
    stale.write_bytes(older.read_bytes())
    Path(f"{stale}-wal").write_bytes(b"\0" * 64)

    def files() -> dict[Path, str]:  # the source's empty -wal/-shm: any read-only open makes them
        return {p: file_hash(p) for p in tmp_path.iterdir() if not p.name.startswith(
            f"{db_path.name}-")}

    before = files()
    for args, needle in [
        ((str(older),), f"{older} exists; pass --replace to replace it"),
        ((str(text_file), "--replace"), "not a readable SQLite database"),
        ((str(stale), "--replace"), f"{stale}-wal exists: {stale} is open elsewhere"),
        ((str(db_path), "--replace"), "is the database being copied"),
        ((str(tmp_path / "no-such-dir" / "copy.sqlite"),), "no-such-dir is not a directory"),
    ]:
        result = db("snapshot", *args, "--db", str(db_path))
        assert result.returncode == 2 and needle in result.stderr, (args, result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1
        assert files() == before
    assert count(sqlite_url(older), "jobs") == 2
    result = db("snapshot", str(older), "--replace", "--db", str(db_path))
    assert result.returncode == 0 and "3 pending" in result.stdout, result.stderr
    assert dump(sqlite_url(older)) == dump(sqlite_url(db_path))
    set_schema_version(sqlite_url(db_path), SCHEMA_VERSION + 1)
    result = db("snapshot", str(tmp_path / "new.sqlite"), "--db", str(db_path))
    assert result.returncode == 2 and "written by a newer lrlbench" in result.stderr
    assert not (tmp_path / "new.sqlite").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


def test_snapshot_of_postgresql_points_to_pg_dump(postgres_url: str, tmp_path: Path) -> None:
    result = db("snapshot", str(tmp_path / "copy.sqlite"), "--db", postgres_url)
    assert result.returncode == 2 and "copy a PostgreSQL database with pg_dump" in result.stderr
    assert not list(tmp_path.iterdir())


def test_text_file_refused_untouched(tmp_path: Path) -> None:
    path = tmp_path / "runs.sqlite"
    path.write_text("step,return\n" * 100)
    before = file_hash(path)
    with pytest.raises(DatabaseError) as excinfo:
        Store(sqlite_url(path))
    assert_one_line_error(excinfo, str(path), "not a readable SQLite database")
    assert file_hash(path) == before


def test_foreign_database_refused_untouched(db_path: Path) -> None:
    conn = sqlite3.connect(db_path)
    conn.execute("CREATE TABLE users (name TEXT)")
    conn.commit()
    conn.close()
    before = file_hash(db_path)
    with pytest.raises(DatabaseError) as excinfo:
        Store(sqlite_url(db_path))
    assert_one_line_error(excinfo, str(db_path), "users", "no meta table")
    assert file_hash(db_path) == before


@pytest.mark.parametrize("case", ["missing", "a file", "read-only"])
def test_unwritable_directory_refused(tmp_path: Path, case: str) -> None:
    directory = tmp_path / "out"
    if case == "a file":
        directory.write_text("")
    elif case == "read-only":
        if os.geteuid() == 0:
            pytest.skip("root writes to read-only directories")
        directory.mkdir(mode=0o555)
    with pytest.raises(DatabaseError) as excinfo:
        Store(sqlite_url(directory / "runs.sqlite"))
    assert_one_line_error(excinfo, str(directory))
    assert not (directory.is_dir() and any(directory.iterdir()))


# -- jobs and writes ----------------------------------------------------------------------------

def test_add_jobs_idempotent(store: Store, db_url: str) -> None:
    eid = store.get_or_create_experiment("e", {"lr": 3e-4}, provenance=PROV)
    assert store.add_jobs(eid, specs(3)) == 3
    claimed = store.claim_job(eid, "w", LEASE)
    assert claimed is not None
    assert store.add_jobs(eid, [*specs(4), *specs(1)]) == 1
    jobs = store.jobs(eid)
    assert [(j.seed, j.state, j.attempt) for j in jobs] == [
        (0, JobState.RUNNING, 1), (1, JobState.PENDING, 0), (2, JobState.PENDING, 0),
        (3, JobState.PENDING, 0)]
    assert jobs[0].order == ORDER
    engine = create_engine(db_url)
    with pytest.raises(sa_exc.IntegrityError, match=r"(?i)unique"), engine.begin() as conn:
        conn.execute(text("INSERT INTO jobs (experiment_id, method, order_id, order_json, seed, "
                          "state, attempt, task_index, step) VALUES (:e, 'sac', 'forward', '[]', "
                          "0, 'pending', 0, 0, 0)"), {"e": eid})
    engine.dispose()


def test_replayed_writes_stored_once(store: Store) -> None:
    eid = store.get_or_create_experiment("e", {}, provenance=PROV)
    store.add_jobs(eid, specs(1))
    job = store.claim_job(eid, "w", LEASE)
    assert job is not None
    batch = [final_row(0, 0, 10.0), final_row(0, 1, -5.0)]
    assert store.write_evaluations(job.id, job.attempt, batch)
    assert store.write_evaluations(job.id, job.attempt, [*batch, final_row(1, 1, 7.0)])
    assert count(store.url, "evaluations") == 3
    logs = [TrainRow(step, 0, {"critic_loss": 0.5}) for step in (1000, 2000)]
    assert store.write_train_log(job.id, job.attempt, logs)
    assert store.write_train_log(job.id, job.attempt, logs)
    assert count(store.url, "train_log") == 2
    p = results.final_matrices(store, eid)[job.id]
    expected = np.full((3, 3), np.nan)
    expected[0, 0], expected[0, 1], expected[1, 1] = 10.0, -5.0, 7.0
    np.testing.assert_array_equal(p, expected)
    stored = store.evaluations(experiment_id=eid, kind=EvalKind.FINAL)
    assert [(e.job_id, e.trained_task_index, e.eval_task_index) for e in stored] == [
        (job.id, 0, 0), (job.id, 0, 1), (job.id, 1, 1)]
    assert store.evaluations(job_id=job.id, kind=EvalKind.INITIAL) == []


def test_expired_lease_reclaimed_and_zombie_fenced(db_url: str, store: Store) -> None:
    eid = store.get_or_create_experiment("e", {}, provenance=PROV)
    store.add_jobs(eid, specs(1))
    clock_a, clock_b = Clock(), Clock()
    a, b = Store(db_url, clock=clock_a), Store(db_url, clock=clock_b)
    old = a.claim_job(eid, "worker-a", LEASE)
    assert old is not None and old.attempt == 1
    assert a.set_checkpoint(old.id, old.attempt, "ckpt/task0.pt")
    assert a.write_evaluations(old.id, old.attempt, [final_row(0, 0, 1.0)])

    clock_b.now += timedelta(seconds=LEASE / 2)
    assert b.claim_job(eid, "worker-b", LEASE) is None  # the lease still holds
    clock_b.now += timedelta(seconds=LEASE)
    new = b.claim_job(eid, "worker-b", LEASE)
    assert new is not None
    assert (new.id, new.attempt, new.checkpoint) == (old.id, 2, "ckpt/task0.pt")

    # The zombie wakes up: every write is refused and changes nothing.
    before = store.jobs(eid)
    assert not a.heartbeat(old.id, old.attempt, task_index=1, step=5, steps_per_s=9.0,
                           lease_seconds=LEASE)
    assert not a.write_evaluations(old.id, old.attempt, [final_row(1, 1, 2.0)])
    assert not a.write_train_log(old.id, old.attempt, [TrainRow(5, 1, {"loss": 1.0})])
    assert not a.set_checkpoint(old.id, old.attempt, "ckpt/zombie.pt")
    assert not a.finish_job(old.id, old.attempt)
    assert not a.release_job(old.id, old.attempt)
    assert store.jobs(eid) == before
    assert (count(db_url, "evaluations"), count(db_url, "train_log")) == (1, 0)
    assert before[0].worker == "worker-b" and before[0].state == JobState.RUNNING
    assert [(x.attempt, x.worker, x.checkpoint) for x in store.attempts(old.id)] == [
        (1, "worker-a", None), (2, "worker-b", "ckpt/task0.pt")]

    assert b.heartbeat(new.id, new.attempt, task_index=1, step=5, steps_per_s=9.0,
                       lease_seconds=LEASE)
    assert b.write_evaluations(new.id, new.attempt, all_finals())
    assert b.finish_job(new.id, new.attempt)
    job = store.jobs(eid)[0]
    assert (job.state, job.task_index, job.step, job.finished_at) == (
        JobState.DONE, 1, 5, clock_b.now)
    a.close()
    b.close()


def test_claim_of_one_named_job(db_url: str, store: Store) -> None:
    """What a Ray task does: claim its own job only, and only once its last lease ran out."""
    eid = store.get_or_create_experiment("e", {}, provenance=PROV)
    store.add_jobs(eid, specs(3))
    clock = Clock()
    s = Store(db_url, clock=clock)
    third = s.claim_job(eid, "task-3", LEASE, job_id=3)
    assert third is not None and (third.id, third.seed, third.attempt) == (3, 2, 1)
    assert s.claim_job(eid, "retry-of-task-3", LEASE, job_id=3) is None  # lease holds
    assert [j.state for j in store.jobs(eid)] == [JobState.PENDING, JobState.PENDING,
                                                  JobState.RUNNING]
    clock.now += timedelta(seconds=LEASE + 1)
    retry = s.claim_job(eid, "retry-of-task-3", LEASE, job_id=3)
    assert retry is not None and (retry.id, retry.attempt) == (3, 2)
    assert s.write_evaluations(retry.id, retry.attempt, all_finals())
    assert s.finish_job(retry.id, retry.attempt)
    assert s.claim_job(eid, "late", LEASE, job_id=3) is None  # done stays done
    assert s.claim_job(eid, "w", LEASE, job_id=99) is None
    s.close()


def test_release_fail_and_retry(store: Store) -> None:
    eid = store.get_or_create_experiment("e", {}, provenance=PROV)
    store.add_jobs(eid, specs(1))
    job = store.claim_job(eid, "w", LEASE)
    assert job is not None
    assert store.set_checkpoint(job.id, job.attempt, "ckpt.pt")
    assert store.release_job(job.id, job.attempt)
    again = store.claim_job(eid, "w", LEASE)
    assert again is not None and (again.attempt, again.checkpoint) == (2, "ckpt.pt")
    assert store.finish_job(again.id, again.attempt, error="ValueError: nan\nTraceback ...")
    failed = store.jobs(eid)[0]
    assert (failed.state, failed.error) == (JobState.FAILED, "ValueError: nan\nTraceback ...")
    assert store.claim_job(eid, "w", LEASE) is None
    assert store.retry_failed(eid) == 1
    assert store.jobs(eid)[0].state == JobState.PENDING


# -- concurrency ----------------------------------------------------------------------------

N_JOBS = 24
# SQLite serialises writers on one host; PostgreSQL is where many processes really race.
N_WORKERS = {"sqlite": 4, "postgresql": 8}


def claim_all(url: str, fresh_url: str, eid: int, name: str, barrier: Any, results: Any) -> None:
    """A worker process: all at once initialise a fresh database and create one experiment
    (read-then-write transactions), then claim, write and finish jobs until none are left."""
    claimed: list[tuple[int, int]] = []
    race_id, error = -1, None
    try:
        s, fresh = Store(url), Store(fresh_url)
        barrier.wait()
        fresh.init_schema()
        fresh.close()
        race_id = s.get_or_create_experiment("race", {"x": 1}, provenance=PROV)
        while (job := s.claim_job(eid, name, LEASE)) is not None:
            claimed.append((job.id, job.attempt))
            assert s.write_evaluations(job.id, job.attempt, all_finals(float(job.seed)))
            assert s.finish_job(job.id, job.attempt)
        s.close()
    except Exception as e:  # reported to the parent, which fails the test
        error = f"{e!r}\n{traceback.format_exc()}"
    results.put((race_id, claimed, error))


def test_concurrent_workers_claim_each_job_once(store: Store, db_url: str,
                                                new_db_url: Callable[[], str]) -> None:
    eid = store.get_or_create_experiment("e", {}, provenance=PROV)
    store.add_jobs(eid, specs(N_JOBS))
    n_workers = N_WORKERS[store.backend]
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(n_workers), ctx.Queue()
    fresh = new_db_url()
    procs = [ctx.Process(target=claim_all, args=(db_url, fresh, eid, f"w{k}", barrier, results))
             for k in range(n_workers)]
    for p in procs:
        p.start()
    outcomes = [results.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=30)
    assert [error for _, _, error in outcomes] == [None] * n_workers
    assert len({race_id for race_id, _, _ in outcomes}) == 1
    claims = [c for _, claimed, _ in outcomes for c in claimed]
    assert sorted(claims) == [(j.id, 1) for j in store.jobs(eid)]
    assert {j.state for j in store.jobs(eid)} == {JobState.DONE}
    assert count(db_url, "evaluations") == N_JOBS * len(ORDER) ** 2
    assert store.experiment_names() == ["e", "race"]
    assert count(db_url, "attempts") == N_JOBS
    assert count(fresh, "meta") == 3


# -- experiments --------------------------------------------------------------------------------

def test_config_mismatch_refused_unless_forced(store: Store) -> None:
    config = {"lr": 3e-4, "steps": 1000, "orders": ["forward"]}
    eid = store.get_or_create_experiment("exp", config, provenance=PROV)
    assert store.get_or_create_experiment("exp", dict(reversed(config.items()))) == eid
    store.add_jobs(eid, specs(2))
    changed = {**config, "lr": 1e-3, "batch": 256}
    with pytest.raises(ConfigMismatchError) as excinfo:
        store.get_or_create_experiment("exp", changed)
    assert excinfo.value.keys == ["batch", "lr"]
    assert "'exp'" in str(excinfo.value) and "batch, lr" in str(excinfo.value)
    assert store.experiment_config(eid) == config
    assert store.get_or_create_experiment("exp", changed, force=True) == eid
    stored = store.experiment(eid)
    assert stored.config == changed and stored.provenance == PROV
    assert len(store.jobs(eid)) == 2


def test_caller_hash_decides_what_counts(store: Store) -> None:
    eid = store.get_or_create_experiment("exp", {"path": "/a", "lr": 1}, config_hash="h1",
                                         provenance=PROV)
    assert store.get_or_create_experiment("exp", {"path": "/b", "lr": 1}, config_hash="h1") == eid
    assert (store.experiment_config(eid), store.experiment_hash(eid)) == ({"path": "/a", "lr": 1},
                                                                          "h1")
    with pytest.raises(ConfigMismatchError, match="differing keys: lr"):
        store.get_or_create_experiment("exp", {"path": "/a", "lr": 2}, config_hash="h2")


def test_unknown_experiment_names_the_existing(store: Store) -> None:
    assert store.latest_experiment() is None
    with pytest.raises(UnknownExperimentError, match=r"\(none\)"):
        store.experiment_id("nope")
    ids = [store.get_or_create_experiment(n, {}, provenance=PROV) for n in ("exp-a", "exp-b")]
    assert [store.experiment_id(n) for n in ("exp-a", "exp-b")] == ids
    with pytest.raises(UnknownExperimentError, match="'nope'; existing: exp-a, exp-b"):
        store.experiment_id("nope")
    assert store.latest_experiment() == "exp-b"


def test_database_id_is_the_databases_own_and_stable(db_url: str,
                                                    new_db_url: Callable[[], str]) -> None:
    """What a checkpoint says it belongs to: made once, the same through every Store."""
    first = Store(db_url)
    first.init_schema()
    made = first.database_id()
    assert re.fullmatch("[0-9a-f]{32}", made) and first.database_id() == made
    first.close()
    assert Store(db_url).database_id() == made
    other = Store(new_db_url())
    other.init_schema()
    assert other.database_id() != made
    other.close()


def test_provenance_collected_from_this_environment() -> None:
    prov = Provenance.collect()
    assert prov.versions["lrlbench"] == lrlbench.__version__ and "sqlalchemy" in prov.versions
    assert prov.host
    checkout = Path(lrlbench.__file__).resolve().parent.parent
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=checkout, capture_output=True,
                          text=True)
    if (checkout / ".git").exists() and head.returncode == 0:  # a checkout git can read
        assert prov.git_sha == head.stdout.strip()
        assert re.fullmatch("[0-9a-f]{40}", prov.git_sha)


# -- provenance per attempt (schema 3) ------------------------------------------------------

def fake_provenance(sha: str, **changes: Any) -> AttemptProvenance:
    """What another checkout or machine would have recorded."""
    return replace(AttemptProvenance.collect(device="cpu", precision="fp32"), git_sha=sha * 40,
                   dirty=False, **changes)


def test_every_attempt_records_what_computed_it(store: Store) -> None:
    eid = store.get_or_create_experiment("e", {"sac": {"device": "cuda", "precision": "bf16"}},
                                         provenance=PROV)
    store.add_jobs(eid, specs(3))
    first = store.claim_job(eid, "w", LEASE)
    resolved = store.claim_job(eid, "w", LEASE, device="cuda:1", precision="fp32")
    faked = store.claim_job(eid, "w", LEASE, provenance=fake_provenance("a", host="elsewhere"))
    assert first is not None and resolved is not None and faked is not None
    (mine,) = store.attempts(first.id)
    here = AttemptProvenance.collect()
    assert mine.provenance == replace(here, device="cuda", precision="bf16")  # from the config
    assert mine.provenance.lrlbench_version == lrlbench.__version__ and mine.provenance.cpu
    assert mine.provenance.torch_version and mine.provenance.numpy_version
    assert mine.provenance.dm_control_version == metadata.version("dm-control")
    assert store.attempts(resolved.id)[0].provenance.device == "cuda:1"
    other = store.attempts(faked.id)[0].provenance
    assert (other.revision, other.host, other.device) == ("a" * 8, "elsewhere", "cpu")
    assert store.write_evaluations(faked.id, faked.attempt, all_finals())
    assert store.finish_job(faked.id, faked.attempt)
    by_id = {j.id: j.provenance for j in store.result_jobs(eid)}
    assert by_id[faked.id] == other
    store.release_job(first.id, first.attempt)
    again = store.claim_job(eid, "w2", LEASE, job_id=first.id,
                            provenance=fake_provenance("b"))
    assert again is not None
    assert {j.id: j.provenance.revision for j in store.result_jobs(eid)}[first.id] == "b" * 8


def schema_2_database(url: str) -> dict[str, list[tuple]]:
    """A database as lrlbench wrote it at schema 2: one finished job, its attempt without
    provenance, one job never claimed."""
    schema_1_database(url, legacy=False)
    engine = create_engine(url)
    with engine.begin() as conn:
        migrate.upgrade(conn, "0002")
        conn.execute(text("UPDATE jobs SET state = 'done', lease_expires_at = NULL"))
        conn.execute(text("UPDATE experiments SET config_json = "
                          """'{"sac": {"steps_per_task": 320}}'"""))
        conn.execute(text("INSERT INTO attempts (job_id, attempt, worker, claimed_at) VALUES "
                          "(1, 1, 'old-host:1', '2025-01-01 00:00:00')"))
        conn.execute(text("INSERT INTO jobs (id, experiment_id, method, order_id, order_json, "
                          "seed, state, attempt, task_index, step) VALUES (2, 1, 'sac', "
                          "'forward', '[\"T0\"]', 1, 'pending', 0, 0, 0)"))
    engine.dispose()
    return dump(url)


def test_schema_2_upgrades_with_its_provenance_unknown_not_today(db_url: str) -> None:
    old = schema_2_database(db_url)
    store = Store(db_url)
    assert store.upgrade() == (2, SCHEMA_VERSION)
    new = dump(db_url)
    changed = ("meta", "alembic_version", "attempts", "jobs")
    assert {t: r for t, r in new.items() if t not in (*changed, "policy_drift")} \
        == {t: r for t, r in old.items() if t not in changed}
    assert new["policy_drift"] == []  # schema 4's table, empty
    # Schema 4 appends jobs.method_bytes, unknown (NULL) for jobs stored before it.
    assert [row[:-1] for row in new["jobs"]] == old["jobs"]
    assert {row[-1] for row in new["jobs"]} == {None}
    ((*kept, lrlbench_version, sha, dirty, torch, mujoco, numpy, host, cpu, device,
      precision, wall_s, env_steps, peak_rss, dm_control),) = new["attempts"]
    assert tuple(kept) == old["attempts"][0]
    assert (lrlbench_version, sha, dirty, torch, mujoco, numpy, host, cpu, device,
            precision, wall_s, env_steps, peak_rss, dm_control) == (None,) * 14
    done, never = store.result_jobs(1)
    assert done.provenance is not None and not done.provenance.known
    assert done.provenance.revision == "unknown" and never.provenance is None
    info = subprocess.run([sys.executable, "-m", "lrlbench", "db", "info", "--db", db_url],
                          capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})
    assert info.returncode == 0, info.stderr
    assert re.search(r"revisions of old\s+unknown \(1 job\)", info.stdout)
    status = subprocess.run([sys.executable, "-m", "lrlbench", "status", "--db", db_url],
                            capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})
    assert status.returncode == 0, status.stderr
    lines = [line.split("│") for line in status.stdout.splitlines() if "forward" in line]
    assert [cells[6].strip() for cells in lines] == ["unknown", "-"]
    store.close()


def test_schema_4_upgrades_with_dm_control_unknown_and_new_attempts_record_it(
        db_url: str) -> None:
    """Schema 5 adds the dm-control version: attempts stored before it keep every value and
    read as an unknown dm-control (a mixture with the attempts after it), never today's."""
    schema_2_database(db_url)
    engine = create_engine(db_url)
    with engine.begin() as conn:
        migrate.upgrade(conn, "0004")
        conn.execute(text("UPDATE attempts SET lrlbench_version = '0.1.0', git_sha = :sha, "
                          "dirty = false, torch_version = '2.13.0', mujoco_version = '4.0.1', "
                          "numpy_version = '2.4.6', host = 'old-host', cpu = 'cpu', "
                          "device = 'cpu', precision = 'fp32'"), {"sha": "a" * 40})
    engine.dispose()
    old = dump(db_url)["attempts"]
    store = Store(db_url)
    assert store.upgrade() == (4, SCHEMA_VERSION)
    assert [row[:-1] for row in dump(db_url)["attempts"]] == old
    (done,) = [j for j in store.result_jobs(1) if j.provenance is not None]
    assert done.provenance.dm_control_version is None
    assert "dm-control -" in done.provenance.libraries
    job = store.claim_job(1, "w", LEASE)
    assert job is not None
    (now,) = store.attempts(job.id)
    assert now.provenance.dm_control_version == metadata.version("dm-control")
    assert f"dm-control {metadata.version('dm-control')}" in now.provenance.libraries
    same_but_dm_control = replace(done.provenance, dm_control_version="1.0.52")
    old_libs = "torch 2.13.0, mujoco 4.0.1, dm-control {}, numpy 2.4.6"
    assert mixture_note([done.provenance, same_but_dm_control]) == (
        f"jobs computed by 2 library versions: {old_libs.format('-')} (1 job), "
        f"{old_libs.format('1.0.52')} (1 job)")
    store.close()


def test_schema_5_upgrades_with_resumed_attempts_steps_unknown_and_the_rest_kept(
        db_url: str) -> None:
    """Before schema 6 an attempt that resumed stored the job's absolute step as its own count;
    the upgrade marks those counts unknown and keeps every other value. A job's steps/s is its
    own steps over its attempts' wall time, so it needs none of them."""
    schema_2_database(db_url)
    engine = create_engine(db_url)
    with engine.begin() as conn:
        migrate.upgrade(conn, "0005")
        conn.execute(text("UPDATE jobs SET step = 640, attempt = 2 WHERE id = 1"))
        conn.execute(text("UPDATE attempts SET wall_s = 30.0, env_steps = 200, "
                          "peak_rss_bytes = 1000 WHERE job_id = 1"))
        conn.execute(text("INSERT INTO attempts (job_id, attempt, worker, claimed_at, checkpoint, "
                          "wall_s, env_steps, peak_rss_bytes) VALUES (1, 2, 'old-host:2', "
                          "'2025-01-02 00:00:00', '/ckpt/job1-attempt1.pt', 50.0, 640, 2000)"))
        steps_column = [c["name"] for c in inspect(conn).get_columns("attempts")].index(
            "env_steps")
    engine.dispose()
    old = dump(db_url)["attempts"]
    store = Store(db_url)
    assert store.upgrade() == (5, SCHEMA_VERSION)
    new = dump(db_url)["attempts"]
    assert [row[steps_column] for row in new] == [200, None]
    assert [row[:steps_column] + row[steps_column + 1:] for row in new] \
        == [row[:steps_column] + row[steps_column + 1:] for row in old]
    (done,) = [j for j in store.result_jobs(1) if j.id == 1]
    assert done.cost.wall_s == 80.0 and done.cost.steps == 640
    assert done.cost.steps_per_s == 8.0 and done.cost.peak_rss_bytes == 2000
    store.close()


# -- PostgreSQL only --------------------------------------------------------------------------

def test_postgres_leases_use_the_database_clock(postgres_url: str) -> None:
    url = postgres_url
    plain = url.replace("postgresql+psycopg://", "postgresql://")  # as users type it
    a, b = Store(plain), Store(url)
    a.init_schema()
    eid = a.get_or_create_experiment("e", {}, provenance=PROV)
    a.add_jobs(eid, specs(1))
    job = a.claim_job(eid, "worker-a", 1.0)
    assert job is not None
    engine = create_engine(url)
    with engine.connect() as conn:
        db_now = conn.scalar(text("SELECT timezone('UTC', now())")).replace(tzinfo=UTC)
    engine.dispose()
    row = a.jobs(eid)[0]
    assert abs((row.heartbeat_at - db_now).total_seconds()) < 2
    assert row.lease_expires_at - row.heartbeat_at == timedelta(seconds=1)
    assert b.claim_job(eid, "worker-b", 1.0) is None
    time.sleep(1.2)
    again = b.claim_job(eid, "worker-b", 1.0)
    assert again is not None and again.attempt == 2
    assert not a.heartbeat(job.id, job.attempt, task_index=0, step=1, steps_per_s=1.0,
                           lease_seconds=1.0)


def test_a_driver_error_is_shown_as_its_first_line_or_its_type() -> None:
    """What a worker prints when the database goes away: never an IndexError of its own."""
    from lrlbench.db import one_line

    assert one_line(OSError("disk I/O error\nDETAIL: more")) == "disk I/O error"
    assert one_line(sqlite3.OperationalError("  \n")) == "OperationalError"
