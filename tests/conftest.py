"""Shared fixtures: the shipped suite, one compiled environment per task, a tiny sequence
config, one torch thread for the whole session, and fresh results databases (SQLite and
PostgreSQL)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math
import signal
import sqlite3
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import psycopg
import pytest
import torch
from sqlalchemy import Connection, Engine, create_engine, inspect, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ProgrammingError
from sqlalchemy.pool import NullPool

from lrlbench.db import Store, results
from lrlbench.envs import FlatEnv, Suite, load_flat, load_suite
from lrlbench.runner.engine import LifelongRun, MemorySink, Schedule, task_envs
from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig

if TYPE_CHECKING:
    from lrlbench.sac.hooks import Method

SUITE = load_suite()
TASK_IDS = list(SUITE.tasks)
# A real two-task lifelong sequence in a few seconds: small networks, a few hundred steps.
SEQUENCE = SACConfig(random_steps=100, learning_starts=64, batch_size=32,
                     buffer_capacity=1000, actor_hidden=(32, 32), trunk_out=40,
                     critic_hidden=(32, 32))
SEQUENCE_STEPS = 200


@dataclass
class LifelongResult:
    """What a test sees of a lifelong run through the production engine."""

    agent: SACAgent
    sink: MemorySink

    @property
    def p(self) -> np.ndarray:
        return self.sink.p_matrix()


def run_lifelong(method: Method, *, order: tuple[str, ...] = ("T0", "T3"),
                 config: SACConfig = SEQUENCE, steps: int = SEQUENCE_STEPS, seed: int = 0,
                 n_eval_episodes: int = 1, eval_every: int = 0, checkpoint_every: int = 0,
                 suite: Suite = SUITE, checkpoint: dict | None = None) -> LifelongResult:
    """Train `method` on `order` with the engine every job uses, output kept in memory."""
    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, len(order), config, seed=seed,
                     method=method)
    schedule = Schedule(steps_per_task=steps, eval_every=eval_every,
                        n_eval_episodes=n_eval_episodes, checkpoint_every=checkpoint_every,
                        episode_steps=suite.timing.episode_steps)
    sink = MemorySink()
    LifelongRun(agent, task_envs(order, suite, seed), schedule, sink,
                joint=method.layout == "joint").run(checkpoint)
    return LifelongResult(agent, sink)


def assert_xavier_uniform(weight: torch.Tensor, fan_in: int, fan_out: int) -> None:
    """`weight` is Xavier-uniform for these fans: inside ±√(6/(fan_in+fan_out)) and filling
    it (max > 0.9 of it), which PyTorch's default 1/√fan_in init does not do here."""
    bound = math.sqrt(6 / (fan_in + fan_out))
    assert 0.9 * bound < weight.detach().abs().max() <= bound, (weight.shape, bound)


def assert_same(a: object, b: object) -> None:
    """Exact equality of nested state: tensors (values and dtype), containers, scalars."""
    assert type(a) is type(b)
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b)
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            assert_same(a[key], b[key])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert a == b


@pytest.fixture(autouse=True, scope="session")
def one_thread() -> Iterator[None]:
    """Tiny networks gain nothing from threads, and on a busy 2-core machine OpenMP's
    spin-waits make them ~100x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def suite() -> Suite:
    return SUITE


@pytest.fixture(scope="session")
def flat_envs() -> dict[str, FlatEnv]:
    return {t: load_flat(t, seed=0, suite=SUITE) for t in TASK_IDS}


# -- results databases: every database test runs on SQLite and on a real PostgreSQL server ----

POSTGRES_ENV = "LRLBENCH_TEST_POSTGRES"  # an admin URL that may CREATE DATABASE; .ci/run sets it


@pytest.fixture(scope="session")
def postgres_admin() -> str:
    """The test server's URL. Unset: PostgreSQL cases skip (CI sets it, so they run there);
    set but unreachable: they fail, so a broken server can never pass as a skip."""
    url = os.environ.get(POSTGRES_ENV)
    if not url:
        pytest.skip(f"set {POSTGRES_ENV}=postgresql://USER:PASSWORD@HOST/DB to run the "
                    f"PostgreSQL cases (.ci/run does)")
    try:
        with _admin_engine(url).connect() as conn:
            conn.execute(text("SELECT 1"))
    except Exception as e:
        pytest.fail(f"{POSTGRES_ENV} is set but the server does not answer: {e}")
    return url


def _admin_engine(url: str) -> Engine:
    parsed = make_url(url)
    if parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    return create_engine(parsed, isolation_level="AUTOCOMMIT", poolclass=NullPool)


def _databases(backend: str, request: pytest.FixtureRequest, tmp_path: Path
               ) -> Iterator[Callable[[], str]]:
    created: list[str] = []
    engine = _admin_engine(request.getfixturevalue("postgres_admin")) \
        if backend == "postgresql" else None

    def new() -> str:
        name = f"lrlbench_test_{uuid.uuid4().hex[:12]}"
        if engine is None:
            return f"sqlite:///{tmp_path / (name + '.sqlite')}"
        with engine.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        created.append(name)
        return engine.url.set(database=name).render_as_string(hide_password=False)

    yield new
    if engine is not None:
        with engine.connect() as conn:
            for name in created:
                _drop_database(conn, name)


def _drop_database(conn: Connection, name: str, wait_s: float = 30.0) -> None:
    """Drop a test database, closing any session a test left open. A non-superuser may not
    terminate an autovacuum worker that happens to be in the database at that moment (the
    server says "must be a member of the role whose process is being terminated"); such a
    worker finishes within milliseconds on a test database, so wait it out rather than fail."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            return
        except ProgrammingError as e:
            if not isinstance(e.orig, psycopg.errors.InsufficientPrivilege) \
                    or time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@pytest.fixture(params=["sqlite", "postgresql"])
def new_db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[[], str]]:
    """A factory of URLs of new, empty databases of one backend (a file, or a server database
    created for the test and dropped after it)."""
    yield from _databases(request.param, request, tmp_path)


@pytest.fixture
def db_url(new_db_url: Callable[[], str]) -> str:
    return new_db_url()


@pytest.fixture
def postgres_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """One new, empty PostgreSQL database, for what only PostgreSQL has."""
    for new in _databases("postgresql", request, tmp_path):
        yield new()


def dump(url: str) -> dict[str, list[tuple]]:
    """Every row of every table, to show that a refused operation changed nothing."""
    engine = create_engine(url, poolclass=NullPool)
    try:
        with engine.connect() as conn:
            return {t: sorted((tuple(r) for r in conn.execute(text(f'SELECT * FROM "{t}"'))),
                              key=repr)
                    for t in sorted(inspect(conn).get_table_names())}
    finally:
        engine.dispose()


# -- the command line, end to end ------------------------------------------------------------

def lrlbench(*args: str, cwd: Path | None = None, timeout: float = 300
             ) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "lrlbench", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=cwd, env={**os.environ, "COLUMNS": "200"})


# One smoke job of 640 steps a task, short leases: the run the kill-and-resume tests interrupt.
KILLABLE_JOB = ("--algo", "sac", "--preset", "smoke", "--steps-per-task", "640",
                "--lease-seconds", "2")


@pytest.fixture(scope="session")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """The database of an uninterrupted `lrlbench run` of some arguments, made once a session:
    every test that kills and resumes that run (on each backend, executor and mode) compares
    against the same reference instead of remaking it."""
    made: dict[tuple[str, ...], Path] = {}

    def run(*args: str) -> Path:
        if args not in made:
            db = tmp_path_factory.mktemp("uninterrupted") / "reference.sqlite"
            result = lrlbench("run", *args, "--db", str(db), cwd=db.parent)
            assert result.returncode == 0, result.stdout + result.stderr
            made[args] = db
        return made[args]

    return run


def as_url(db: Path | str) -> str:
    """A database given as a SQLite file path or as a URL."""
    return db if isinstance(db, str) and "://" in db else f"sqlite:///{db}"


def rows(db: Path | str, sql: str) -> list[tuple]:
    """Rows of a query on a database (a SQLite path or any URL), read without the Store."""
    if not (isinstance(db, str) and "://" in db):
        with sqlite3.connect(db) as con:
            return con.execute(sql).fetchall()
    engine = create_engine(db, poolclass=NullPool)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(text(sql))]
    finally:
        engine.dispose()


def execute(db: Path | str, *statements: str) -> None:
    """Run statements on a database (a SQLite path or any URL) in one transaction, without
    the Store: how a test alters stored rows behind lrlbench's back."""
    if not (isinstance(db, str) and "://" in db):
        with sqlite3.connect(db) as con:
            for sql in statements:
                con.execute(sql)
        return
    engine = create_engine(db, poolclass=NullPool)
    try:
        with engine.begin() as conn:
            for sql in statements:
                conn.execute(text(sql))
    finally:
        engine.dispose()


def final_matrices(db: Path | str) -> dict[tuple, np.ndarray]:
    """p[i, j] of every job of the latest experiment, by (method, order, seed)."""
    store = Store(as_url(db))
    exp = store.find_experiment()
    p = results.final_matrices(store, exp.id)
    matrices = {(j.method, j.order_id, j.seed): p[j.id] for j in store.jobs(exp.id)}
    store.close()
    return matrices


def interrupted_run(db: Path, *extra: str, until: str = "checkpoint is not null",
                    driver_sigterm: bool = False) -> tuple[int, str]:
    """Start a long smoke run, wait until a job row matches `until`, then Ctrl-C it (SIGINT to
    its process group), or with `driver_sigterm` send SIGTERM to the driver alone."""
    proc = subprocess.Popen([sys.executable, "-m", "lrlbench", "run", "--algo", "sac",
                             "--preset", "smoke", "--db", str(db), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            if rows(db, f"select 1 from jobs where {until}"):
                break
        except Exception:  # no tables yet
            pass
        time.sleep(0.1)
    if driver_sigterm:
        os.kill(proc.pid, signal.SIGTERM)
    else:
        os.killpg(proc.pid, signal.SIGINT)
    out, _ = proc.communicate(timeout=60)
    return proc.returncode, out


def mid_task_worker(db: Path | str, proc: subprocess.Popen[str], timeout: float = 180) -> int:
    """The pid of the worker process running the (only) job once it has passed a mid-task
    checkpoint and 300 steps: the moment to kill it."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            found = rows(db, "select worker, step from jobs where checkpoint is not null "
                             "and state='running'")
        except Exception:  # the database or its tables do not exist yet
            found = []
        if found and found[0][1] >= 300:
            return int(found[0][0].rsplit(":", 1)[1])
        time.sleep(0.1)
    raise AssertionError("the job never reached a mid-task checkpoint")
