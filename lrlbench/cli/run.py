"""`lrlbench run | resume | status`: the (method × order × seed) grid in worker processes,
every evaluation in the results database, exact resume after any crash."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from lrlbench.cli.common import SuiteOption, UserError, console, load_suite_or_fail

if TYPE_CHECKING:
    from lrlbench.db import ExperimentRow, Store
    from lrlbench.runner.experiment import Protocol
    from lrlbench.runner.ray_executor import RayCluster

DEFAULT_DB = "runs.sqlite"

DbOption = Annotated[str, typer.Option("--db", help="SQLAlchemy URL or SQLite file path.")]
ExperimentOption = Annotated[str | None, typer.Option(
    "--experiment", help="Experiment name (default: the preset and a hash of its settings "
    "for run; the latest experiment for resume and status).")]
WorkersOption = Annotated[int | None, typer.Option(
    help="Worker processes (default: the number of cores).")]
LeaseOption = Annotated[float, typer.Option(
    help="Seconds a job's lease lasts without a heartbeat before another worker may take it.")]
ExecutorOption = Annotated[str, typer.Option(
    help="local: worker processes on this machine; ray: one Ray task per job.")]
RayAddressOption = Annotated[str | None, typer.Option(
    help="Ray cluster to join: auto or HOST:PORT (default: start Ray on this machine).")]
CpusPerJobOption = Annotated[int, typer.Option(help="CPU cores (torch threads) per job.")]
CheckpointDirOption = Annotated[Path | None, typer.Option(
    "--checkpoint-dir", help="Folder for checkpoints (default: beside a SQLite file, else "
    "./lrlbench-checkpoints); on a cluster, a shared filesystem every node mounts at one path.",
    file_okay=False)]
EXECUTORS = ("local", "ray")


def db_url(db: str) -> str:
    """`--db` as a URL (`lrlbench.db.connection.database_url`, imported here: --help stays
    fast)."""
    from lrlbench.db.connection import database_url

    return database_url(db)


def checkpoint_dir(url: str, experiment: str, root: Path | None = None) -> Path:
    """Checkpoints live in `root`, else in a folder beside a SQLite database, else in the
    working directory; one subfolder per experiment, as an absolute path (jobs store it)."""
    if root is not None:
        return (root / experiment).resolve()
    from lrlbench.db.connection import sqlite_file

    db_path = sqlite_file(url)
    if db_path is not None:
        return (db_path.with_name(db_path.name + ".checkpoints") / experiment).resolve()
    return (Path("lrlbench-checkpoints") / experiment).resolve()


def _open(url: str) -> Store:
    """`lrlbench.db.open_store` (the schema created if the database is empty), its one-line
    errors as UserErrors."""
    from lrlbench.db import StoreError, open_store

    try:
        return open_store(url)
    except StoreError as e:
        raise UserError(str(e)) from None


def _split(value: str | None) -> list[str] | None:
    return [v.strip() for v in value.split(",") if v.strip()] if value else None


def run(
    algo: Annotated[list[str], typer.Option("--algo", help="Method (repeatable) or 'all'.")],
    orders: Annotated[int | None, typer.Option(help="Use the suite's first N task orders.")]
    = None,
    order: Annotated[str | None, typer.Option(help="An explicit order, e.g. T3,T1,T7.")] = None,
    seeds: Annotated[int, typer.Option(help="Seeds 0..N-1 per (method, order).")] = 1,
    workers: WorkersOption = None,
    preset: Annotated[str, typer.Option(help="paper, quick or smoke.")] = "paper",
    steps_per_task: Annotated[int | None, typer.Option(help="Override the preset's steps.")]
    = None,
    tasks: Annotated[str | None, typer.Option(help="Restrict to these tasks, e.g. T0,T3.")]
    = None,
    db: DbOption = DEFAULT_DB,
    experiment: ExperimentOption = None,
    set_: Annotated[list[str] | None, typer.Option(
        "--set", help="Override: sac.KEY=V, runner.KEY=V or METHOD.KEY=V (repeatable).")] = None,
    lease_seconds: LeaseOption = 120.0,
    force: Annotated[bool, typer.Option(help="Accept a changed config for an existing "
                                        "experiment.")] = False,
    suite: SuiteOption = None,
    executor: ExecutorOption = "local",
    ray_address: RayAddressOption = None,
    cpus_per_job: CpusPerJobOption = 1,
    checkpoints: CheckpointDirOption = None,
) -> None:
    """Run (method × order × seed) jobs; running the same command again adds nothing."""
    from lrlbench.runner.experiment import (
        ExperimentError,
        Grid,
        build_protocol,
        load_presets,
        parse_sets,
        resolve_methods,
        resolve_orders,
    )

    launch = Launch.check(executor, ray_address, cpus_per_job, workers, checkpoints)
    s = load_suite_or_fail(suite)
    presets = load_presets()
    if preset not in presets:
        raise UserError(f"unknown preset {preset!r}; valid: {', '.join(presets)}")
    if seeds <= 0:
        raise UserError(f"--seeds must be > 0, got {seeds}")
    if steps_per_task is not None and steps_per_task <= 0:
        raise UserError(f"--steps-per-task must be > 0, got {steps_per_task}")
    try:
        methods = resolve_methods(algo)
        sets = parse_sets(set_ or [])
        sets.setdefault("runner", {})["lease_seconds"] = lease_seconds
        protocol = build_protocol(s, presets[preset], sets, steps_per_task)
        grid = Grid(methods, resolve_orders(s, _split(tasks) or presets[preset]["tasks"],
                                            orders, _split(order)), list(range(seeds)))
    except ExperimentError as e:
        raise UserError(str(e)) from None
    url = db_url(db)
    with launch.connect(url) as cluster:
        store = _open(url)
        name = experiment or f"{preset}-{protocol.config_hash()[:8]}"
        exp_id = _experiment(store, name, protocol, force)
        added = store.add_jobs(exp_id, grid.jobs())
        console.print(f"experiment [bold]{name}[/] in {store.display_url}: {added} new job(s), "
                      f"{len(grid.jobs())} in this grid", highlight=False)
        _execute(store, url, exp_id, name, protocol, launch, cluster)


def resume(
    experiment: ExperimentOption = None,
    workers: WorkersOption = None,
    retry_failed: Annotated[bool, typer.Option(help="Also rerun failed jobs.")] = False,
    db: DbOption = DEFAULT_DB,
    lease_seconds: LeaseOption = 120.0,
    force: Annotated[bool, typer.Option(help="Resume although the suite file changed.")]
    = False,
    executor: ExecutorOption = "local",
    ray_address: RayAddressOption = None,
    cpus_per_job: CpusPerJobOption = 1,
    checkpoints: CheckpointDirOption = None,
    require_same_code: Annotated[bool, typer.Option(
        "--require-same-code", help="Refuse (exit 2, nothing written) when finished jobs were "
        "computed by another code revision or an uncommitted tree.")] = False,
) -> None:
    """Continue every unfinished job of an experiment from its last checkpoint."""
    import dataclasses

    from lrlbench.db import JobState
    from lrlbench.runner.checkpoint import CheckpointError, load
    from lrlbench.runner.experiment import ExperimentError, Protocol

    launch = Launch.check(executor, ray_address, cpus_per_job, workers, checkpoints)
    url = db_url(db)
    store = _open(url)
    found = _named_experiment(store, experiment)
    name, exp_id, stored = found.name, found.id, found.config
    suite_path = stored["suite"]["path"]
    suite = load_suite_or_fail(None if suite_path == "dclaw10.toml" else Path(suite_path))
    try:
        protocol = dataclasses.replace(Protocol.from_dict(stored, suite),
                                       lease_seconds=lease_seconds)
    except ExperimentError as e:
        raise UserError(str(e)) from None
    if protocol.config_hash() != store.experiment_hash(exp_id) and not force:
        raise UserError(f"the settings of experiment {name!r} changed since it started "
                        f"(suite file {suite_path} or lrlbench defaults); resume with --force "
                        "to continue with the new ones")
    _check_code(store, exp_id, name, require_same_code)
    if retry_failed:
        console.print(f"{store.retry_failed(exp_id)} failed job(s) back to pending")
    for job in store.jobs(exp_id):
        if job.state in (JobState.PENDING, JobState.RUNNING) and job.checkpoint \
                and Path(job.checkpoint).exists():
            try:
                load(Path(job.checkpoint))
            except CheckpointError as e:
                raise UserError(str(e)) from None
    with launch.connect(url) as cluster:
        _execute(store, url, exp_id, name, protocol, launch, cluster)


def _named_experiment(store: Store, experiment: str | None) -> ExperimentRow:
    """The named experiment, or the latest one (`Store.find_experiment`)."""
    from lrlbench.db import UnknownExperimentError

    try:
        return store.find_experiment(experiment)
    except UnknownExperimentError as e:
        raise UserError(str(e)) from None


def _check_code(store: Store, exp_id: int, name: str, refuse: bool) -> None:
    """Say in one line (refuse: a UserError) when finished jobs were computed by another
    revision than this lrlbench's, or by an uncommitted tree, or by unknown code."""
    from lrlbench.db import AttemptProvenance, JobState
    from lrlbench.db.provenance import counted

    here = AttemptProvenance.collect().revision
    other = [j.provenance.revision for j in store.result_jobs(exp_id)
             if j.state == JobState.DONE and j.provenance is not None
             and (j.provenance.revision != here or j.provenance.dirty)]
    if not other:
        return
    message = (f"{len(other)} finished job(s) of experiment {name!r} were computed by other or "
               f"uncommitted code ({counted(other)}); this lrlbench is {here}")
    if refuse:
        raise UserError(f"{message}; --require-same-code refuses to add results to them")
    console.print(f"[yellow]note:[/] {message}; resuming (--require-same-code refuses)",
                  highlight=False, soft_wrap=True)


def _experiment(store: Store, name: str, protocol: Protocol, force: bool) -> int:
    from lrlbench.db.store import ConfigMismatchError

    try:
        return store.get_or_create_experiment(name, protocol.to_dict(), force=force,
                                              config_hash=protocol.config_hash())
    except ConfigMismatchError as e:
        raise UserError(f"{e}; use --force to accept the new settings, or another "
                        "--experiment name") from None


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

    @property
    def n_workers(self) -> int:
        return self.workers or max(1, (os.cpu_count() or 1) // self.cpus_per_job)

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
                                 else self.n_workers * self.cpus_per_job)
        except RayExecutorError as e:
            raise UserError(str(e)) from None
        with cluster:
            yield cluster


def _execute(store: Store, url: str, exp_id: int, name: str, protocol: Protocol,
             launch: Launch, cluster: RayCluster | None) -> None:
    from lrlbench.db import JobState

    unfinished = [j for j in store.jobs(exp_id) if j.state in (JobState.PENDING,
                                                                JobState.RUNNING)]
    if not unfinished:
        console.print("nothing to do: every job of this experiment has finished")
        _summary(store, exp_id)
        return
    checkpoints = checkpoint_dir(url, name, launch.checkpoints)
    if cluster is None:
        from lrlbench.runner.executor import run_local

        outcome = run_local(url, exp_id, protocol, checkpoints,
                            min(launch.n_workers, len(unfinished)), console,
                            threads=launch.cpus_per_job)
    else:
        outcome = cluster.run(url, exp_id, protocol, checkpoints, [j.id for j in unfinished],
                              console, cpus_per_job=launch.cpus_per_job)
    _summary(store, exp_id)
    if outcome == "interrupted":
        console.print(f"[yellow]stopped; continue with:[/] lrlbench resume --experiment {name}"
                      + ("" if url == db_url(DEFAULT_DB) else f" --db {store.display_url}"),
                      highlight=False)
        raise typer.Exit(130)


def _summary(store: Store, exp_id: int) -> None:
    from lrlbench.db import JobState

    jobs = store.jobs(exp_id)
    counts = {s: sum(j.state == s for j in jobs) for s in (JobState.DONE, JobState.FAILED,
                                                             JobState.RUNNING, JobState.PENDING)}
    console.print(", ".join(f"{v} {k.value}" for k, v in counts.items() if v) or "no jobs")


def status(
    experiment: ExperimentOption = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Table of an experiment's jobs: state, revision, progress, speed, ETA, heartbeat, error.

    A job's revision is that of the attempt that finished it (while unfinished, of its latest
    claim): short sha, `+dirty` for an uncommitted tree, 'unknown' before lrlbench recorded it.
    """
    from lrlbench.db import JobState

    store = _open(db_url(db))
    found = _named_experiment(store, experiment)
    steps = found.steps_per_task
    table = Table(title=f"experiment {found.name}")
    for col in ("job", "method", "order", "seed", "state", "revision", "task", "step", "steps/s",
                "ETA", "heartbeat", "error"):
        table.add_column(col)
    provenance = {j.id: j.provenance for j in store.result_jobs(found.id)}
    now = store.now()  # heartbeats were stamped on this clock, whichever host wrote them
    for j in store.jobs(found.id):
        k = len(j.order)
        total = steps * k
        eta = "-"
        if j.state == JobState.RUNNING and j.steps_per_s:
            eta = f"{(total - (j.step or 0)) / j.steps_per_s / 60:.0f} min"
        beat = "-"
        if j.heartbeat_at is not None:
            beat = f"{(now - j.heartbeat_at).total_seconds():.0f} s ago"
        error = (j.error or "").splitlines()[0][:60] if j.error else ""
        prov = provenance.get(j.id)
        table.add_row(str(j.id), j.method, j.order_id, str(j.seed), j.state.value,
                      "-" if prov is None else prov.revision,
                      f"{min(j.task_index + 1, k)}/{k}" if j.state != JobState.PENDING
                      else f"0/{k}",
                      str(j.step or 0), f"{j.steps_per_s or 0:.0f}", eta, beat, error)
    console.print(table)
    _summary(store, found.id)
