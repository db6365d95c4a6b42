"""What the commands share: consoles, the user-error type, option types, the checks of
values that must hold before anything is written, and how run/resume launch their jobs."""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

if TYPE_CHECKING:
    from lrlbench.envs import Suite
    from lrlbench.runner.ray_executor import RayCluster

EXECUTORS = ("local", "ray")

console = Console()
console_err = Console(stderr=True)


class UserError(Exception):
    """A problem the user can fix (bad value, bad file); shown as one line, exit code 2."""


SuiteOption = Annotated[
    Path | None,
    typer.Option("--suite", help="Suite TOML file (default: the shipped dclaw10.toml).",
                 dir_okay=False),
]


def load_suite_or_fail(path: Path | None) -> Suite:
    from lrlbench.envs import SuiteError, load_suite

    try:
        return load_suite(path)
    except SuiteError as e:
        raise UserError(str(e)) from None


def load_recorded_suite(recorded: str) -> Suite:
    """The suite an experiment recorded (`config["suite"]["path"]`): the shipped one is
    recorded by its bare file name, a user's by the path it was given (`./dclaw10.toml` for
    a user's file of the shipped name: `load_suite`)."""
    from lrlbench.envs.suite import DEFAULT_SUITE

    return load_suite_or_fail(None if recorded == DEFAULT_SUITE else Path(recorded))


DEFAULT_DB = "runs.sqlite"

DbOption = Annotated[str, typer.Option("--db", help="SQLAlchemy URL or SQLite file path.")]


def db_url(db: str) -> str:
    """`--db` as a URL (`lrlbench.db.connection.database_url`, imported here: --help stays
    fast); an in-memory SQLite database is refused (`check_shared_db`)."""
    from lrlbench.db.connection import database_url

    return check_shared_db(database_url(db))


EXPERIMENT_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,63}")


def check_experiment_name(name: str) -> str:
    """A name is a folder of the checkpoint directory: a safe set of characters, so it can
    neither leave that folder (`..`, `/`) nor hide in it (a leading dot)."""
    if not EXPERIMENT_NAME.fullmatch(name):
        raise UserError(f"--experiment {name!r}: a name is 1 to 64 letters, digits, '.', '_' "
                        "or '-', not starting with '.'")
    return name


def check_lease(seconds: float) -> float:
    """A lease shorter than a heartbeat's round trip livelocks (jobs taken over again and
    again); NaN compares false with every deadline."""
    if not math.isfinite(seconds) or seconds < 1:
        raise UserError(f"--lease-seconds must be a finite number ≥ 1, got {seconds}")
    return seconds


def check_shared_db(url: str) -> str:
    """Refuse an in-memory (or URI-named) SQLite database: it lives inside one process, and
    lrlbench's workers are other processes."""
    from lrlbench.db.connection import sqlite_file

    if url.startswith("sqlite") and sqlite_file(url) is None:
        raise UserError(f"--db {url}: an in-memory SQLite database exists only inside one "
                        "process, and the jobs run in worker processes; give a file path "
                        "(e.g. runs.sqlite) or a PostgreSQL URL")
    return url


DURATION_PART = r"(\d+(?:\.\d+)?)([dhms])"
SECONDS_PER_UNIT = {"d": 86400.0, "h": 3600.0, "m": 60.0, "s": 1.0}


def parse_duration(text: str, option: str) -> float:
    """A duration such as 90m, 2h30m, 1.5h or 45s, in seconds; units are required (a bare
    number could be minutes or seconds)."""
    if not re.fullmatch(f"(?:{DURATION_PART})+", text.strip()):
        raise UserError(f"{option} {text!r}: give a duration with units, e.g. 90m, 2h30m, 1.5h "
                        "or 45s")
    return sum(float(n) * SECONDS_PER_UNIT[u] for n, u in re.findall(DURATION_PART, text))


def cores() -> int:
    """The cores this process may run on (its CPU affinity, as a batch scheduler sets it)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:
        return os.cpu_count() or 1


@dataclass(frozen=True)
class Launch:
    """How to run the jobs: which executor, where, how many at once, with how many cores."""

    executor: str
    ray_address: str | None
    cpus_per_job: int
    workers: int | None
    checkpoints: Path | None

    @classmethod
    def check(cls, executor: str, ray_address: str | None, cpus_per_job: int,
              workers: int | None, checkpoints: Path | None) -> Launch:
        if executor not in EXECUTORS:
            raise UserError(f"unknown executor {executor!r}; valid: {', '.join(EXECUTORS)}")
        if ray_address is not None and executor != "ray":
            raise UserError("--ray-address needs --executor ray")
        if cpus_per_job <= 0:
            raise UserError(f"--cpus-per-job must be > 0, got {cpus_per_job}")
        if workers is not None and workers <= 0:
            raise UserError(f"--workers must be > 0, got {workers}")
        if workers is not None and ray_address is not None:
            raise UserError("--workers applies to a local Ray instance or pool; a Ray cluster "
                            "(--ray-address) runs as many jobs as it has CPUs")
        return cls(executor, ray_address, cpus_per_job, workers, checkpoints)

    def workers_for(self, n_jobs: int) -> int:
        """Worker processes for `n_jobs` unfinished jobs: --workers (default: one per core),
        at most one per job and per `cpus_per_job` cores (more would only share them)."""
        return max(1, min(self.workers or n_jobs, n_jobs, cores() // self.cpus_per_job))

    def note_capped(self, n_jobs: int) -> None:
        """Say so when --workers asked for more processes than `workers_for` gives."""
        given = self.workers_for(n_jobs)
        if self.workers is not None and self.workers > given and self.ray_address is None:
            console.print(f"[yellow]note:[/] --workers {self.workers} capped at {given} (this "
                          f"machine has {cores()} core(s); {n_jobs} job(s) to run)",
                          highlight=False)

    @contextmanager
    def connect(self, url: str) -> Iterator[RayCluster | None]:
        """The Ray cluster to run on (refused here, before anything is written, if it cannot
        reach the database), or None for the local pool."""
        if self.executor != "ray":
            yield None
            return
        from lrlbench.runner.ray_executor import RayCluster, RayExecutorError

        try:
            cluster = RayCluster(url, self.ray_address, None if self.ray_address
                                 else self.workers_for(cores()) * self.cpus_per_job)
        except RayExecutorError as e:
            raise UserError(str(e)) from None
        with cluster:
            yield cluster
