"""`lrlbench run | resume | status`: the (method × order × seed) grid in worker processes,
every evaluation in the results database, exact resume after any crash."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from lrlbench.cli.common import (
    DEFAULT_DB,
    DbOption,
    Launch,
    SuiteOption,
    UserError,
    check_experiment_name,
    check_lease,
    console,
    db_url,
    load_recorded_suite,
    load_suite_or_fail,
    parse_duration,
)

if TYPE_CHECKING:
    from datetime import datetime

    from lrlbench.db import AttemptProvenance, ExperimentRow, JobRow, Store
    from lrlbench.runner.experiment import Protocol
    from lrlbench.runner.ray_executor import RayCluster

ExperimentOption = Annotated[str | None, typer.Option(
    "--experiment", help="Experiment name (default: the preset and a hash of its settings "
    "for run; the latest experiment for resume and status).")]
WorkersOption = Annotated[int | None, typer.Option(
    help="Worker processes (default and most: the cores, at most one per unfinished job).")]
LeaseOption = Annotated[float, typer.Option(
    help="Seconds (≥ 1) a job's lease lasts without a heartbeat before another worker may "
    "take it.")]
ExecutorOption = Annotated[str, typer.Option(
    help="local: worker processes on this machine; ray: one Ray task per job.")]
RayAddressOption = Annotated[str | None, typer.Option(
    help="Ray cluster to join: auto or HOST:PORT (default: start Ray on this machine).")]
CpusPerJobOption = Annotated[int, typer.Option(help="CPU cores (torch threads) per job.")]
NoNewJobsAfterOption = Annotated[str | None, typer.Option(
    "--no-new-jobs-after", help="After this long (e.g. 2h30m, 90m, 45s) start no new job; "
    "running jobs finish, and the run exits 6 if jobs are left (SIGUSR1 to a local run does "
    "the same at once). For batch allocations and shared machines: a job stopped half-way "
    "resumes only where its checkpoint survives.")]
CheckpointDirOption = Annotated[Path | None, typer.Option(
    "--checkpoint-dir", help="Folder for checkpoints (default: beside a SQLite file, else "
    "./lrlbench-checkpoints), in a subfolder per database id; on a cluster, a shared "
    "filesystem every node mounts at one path.",
    file_okay=False)]


def checkpoint_dir(url: str, experiment: str, database_id: str, root: Path | None = None
                   ) -> Path:
    """Checkpoints live in a folder beside a SQLite database, else in `root/<database id>`
    (so databases sharing `--checkpoint-dir` never collide; the default root is the working
    directory); one subfolder per experiment, as an absolute path (jobs store it). A name
    that would leave the folder is refused."""
    from lrlbench.db.connection import sqlite_file

    db_path = sqlite_file(url)
    if root is None and db_path is not None:
        base = db_path.with_name(db_path.name + ".checkpoints").resolve()
    else:
        base = ((root or Path("lrlbench-checkpoints")) / database_id).resolve()
    folder = (base / check_experiment_name(experiment)).resolve()
    if folder.parent != base:
        raise UserError(f"experiment name {experiment!r} would put checkpoints outside {base}")
    return folder


def _open(url: str, *, create: bool = True, writable: bool = True) -> Store:
    """`lrlbench.db.open_store`, its one-line errors as UserErrors: create (run) makes the
    schema in an empty database; otherwise a missing or empty one is refused unchanged."""
    from lrlbench.db import StoreError, open_store

    try:
        return open_store(url, create=create, writable=writable)
    except StoreError as e:
        raise UserError(str(e)) from None


def _check_resources(protocol: Protocol, n_tasks: int, workers: int) -> None:
    from lrlbench.runner.experiment import ExperimentError, check_resources

    try:
        check_resources(protocol, n_tasks, workers)
    except ExperimentError as e:
        raise UserError(str(e)) from None


def _precision(precision: str, sets: dict[str, dict[str, Any]]) -> str:
    """`--precision`, refusing a different `--set sac.precision` beside it."""
    other = sets.get("sac", {}).get("precision", precision)
    if other != precision:
        raise UserError(f"--precision {precision} and --set sac.precision={other} disagree; "
                        "give one")
    return precision


def _split(option: str, value: str | None) -> list[str] | None:
    """A comma-separated list of task ids; given but empty is an error, not the default."""
    if value is None:
        return None
    ids = [v.strip() for v in value.split(",") if v.strip()]
    if not ids:
        raise UserError(f"{option} {value!r} names no task; give task ids, e.g. T3,T1,T7")
    return ids


def run(
    algo: Annotated[list[str], typer.Option("--algo", help="Method (repeatable) or 'all'.")],
    orders: Annotated[int | None, typer.Option(help="Use the suite's first N task orders.")]
    = None,
    order: Annotated[str | None, typer.Option(help="An explicit order, e.g. T3,T1,T7.")] = None,
    seeds: Annotated[int, typer.Option(help="Seeds 0..N-1 per (method, order).")] = 1,
    workers: WorkersOption = None,
    preset: Annotated[str, typer.Option(help="paper, quick, smoke or paper-code (the "
                                        "authors' code's protocol; tasks/presets.toml).")]
    = "paper",
    settings_from: Annotated[str | None, typer.Option(
        help="Another preset whose SAC and method settings replace the preset's, key by key; "
        "its tasks, steps and evaluations are not taken (e.g. --preset quick "
        "--settings-from paper-code). --set overrides both.")] = None,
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
    precision: Annotated[str | None, typer.Option(
        help="fp32, bf16, or auto: bf16 where this machine's CPU (or GPU) has native bf16, "
        "else fp32. Decided when the experiment is created and stored in its protocol "
        "(default: the preset's, fp32).")] = None,
    no_new_jobs_after: NoNewJobsAfterOption = None,
) -> None:
    """Run (method × order × seed) jobs; running the same command again adds nothing.

    Exit codes (also of resume): 0 every job of the grid finished; 2 refused before anything
    was written or started (a bad value or database); 3 some job failed (`lrlbench status`
    shows why; `resume --retry-failed` reruns it); 4 incomplete: workers died and left jobs
    unfinished (`lrlbench resume`); 5 the database was deleted, replaced or could not be
    written, so the run stopped; 6 drained: --no-new-jobs-after (or SIGUSR1) came due with
    jobs not started (`lrlbench resume`); 130 interrupted (`lrlbench resume` continues).
    """
    from lrlbench.runner.experiment import (
        ExperimentError,
        Grid,
        build_protocol,
        load_presets,
        parse_sets,
        resolve_methods,
        resolve_orders,
        settings_of,
    )

    deadline = _deadline(no_new_jobs_after)
    launch = Launch.check(executor, ray_address, cpus_per_job, workers, checkpoints)
    check_lease(lease_seconds)
    if experiment is not None:
        check_experiment_name(experiment)
    s = load_suite_or_fail(suite)
    presets = load_presets()
    for label, name in (("preset", preset), ("--settings-from preset", settings_from)):
        if name is not None and name not in presets:
            raise UserError(f"unknown {label} {name!r}; valid: {', '.join(presets)}")
    chosen = (presets[preset] if settings_from is None
              else settings_of(presets[preset], presets[settings_from]))
    if seeds <= 0:
        raise UserError(f"--seeds must be > 0, got {seeds}")
    if steps_per_task is not None and steps_per_task <= 0:
        raise UserError(f"--steps-per-task must be > 0, got {steps_per_task}")
    explicit, subset = _split("--order", order), _split("--tasks", tasks)
    if explicit is not None and (orders is not None or subset is not None):
        raise UserError("--order is the one order to run; give it without --orders and "
                        "--tasks (those choose orders from the suite)")
    try:
        methods = resolve_methods(algo)
        sets = parse_sets(set_ or [])
        if precision is not None:
            sets.setdefault("sac", {})["precision"] = _precision(precision, sets)
        sets.setdefault("runner", {})["lease_seconds"] = lease_seconds
        protocol = build_protocol(s, chosen, sets, steps_per_task)
        grid = Grid(methods, resolve_orders(s, subset or chosen["tasks"], orders,
                                            explicit), list(range(seeds)))
    except ExperimentError as e:
        raise UserError(str(e)) from None
    url = db_url(db)
    _check_resources(protocol, max(map(len, grid.orders.values())),
                     launch.workers_for(len(grid.jobs())))
    with launch.connect(url) as cluster:
        store = _open(url)
        name = experiment or f"{preset}-{protocol.config_hash()[:8]}"
        exp_id = _experiment(store, name, protocol, force)
        added = store.add_jobs(exp_id, grid.jobs())
        console.print(f"experiment [bold]{name}[/] in {store.display_url}: {added} new job(s), "
                      f"{len(grid.jobs())} in this grid", highlight=False)
        _execute(store, url, exp_id, name, protocol, launch, cluster, deadline)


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
    no_new_jobs_after: NoNewJobsAfterOption = None,
    algo: Annotated[list[str] | None, typer.Option(
        "--algo", help="Only the jobs of this method (repeatable; default: every job), e.g. "
        "the short reference runs while long jobs run elsewhere.")] = None,
) -> None:
    """Continue every unfinished job of an experiment from its last checkpoint."""
    import dataclasses

    from lrlbench.db import JobState
    from lrlbench.runner.checkpoint import CheckpointError, load
    from lrlbench.runner.experiment import ExperimentError, Protocol
    from lrlbench.sac.agent import check_method_settings

    deadline = _deadline(no_new_jobs_after)
    launch = Launch.check(executor, ray_address, cpus_per_job, workers, checkpoints)
    check_lease(lease_seconds)
    url = db_url(db)
    store = _open(url, create=False)
    found = _named_experiment(store, experiment)
    name, exp_id, stored = found.name, found.id, found.config
    suite_path = stored["suite"]["path"]
    suite = load_recorded_suite(suite_path)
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
    methods = _experiment_methods(store, exp_id, name, algo)
    jobs = store.jobs(exp_id)
    _check_resources(protocol, max((len(j.order) for j in jobs), default=1),
                     launch.workers_for(len(jobs)))
    if retry_failed:
        console.print(f"{store.retry_failed(exp_id)} failed job(s) back to pending")
    for job in store.jobs(exp_id):
        if job.state in (JobState.PENDING, JobState.RUNNING) and job.checkpoint \
                and Path(job.checkpoint).exists():
            try:
                state = load(Path(job.checkpoint))
                if isinstance(state.get("agent"), dict):
                    check_method_settings(protocol.build_method(job.method), state["agent"])
            except CheckpointError as e:
                raise UserError(str(e)) from None
            except ValueError as e:
                raise UserError(f"job {job.id} ({job.method}): {e}") from None
    with launch.connect(url) as cluster:
        _execute(store, url, exp_id, name, protocol, launch, cluster, deadline, methods)


def _experiment_methods(store: Store, exp_id: int, name: str, algo: list[str] | None
                        ) -> list[str] | None:
    """`resume --algo`, each a method with jobs in the experiment; None: every job."""
    if not algo:
        return None
    present = list(dict.fromkeys(j.method for j in store.jobs(exp_id)))
    for method in algo:
        if method not in present:
            raise UserError(f"experiment {name!r} has no jobs of method {method!r}; its "
                            f"methods: {', '.join(present)}")
    return list(dict.fromkeys(algo))


def _deadline(no_new_jobs_after: str | None) -> float | None:
    """`--no-new-jobs-after` as a `time.time()` deadline, counted from the command's start."""
    import time

    if no_new_jobs_after is None:
        return None
    return time.time() + parse_duration(no_new_jobs_after, "--no-new-jobs-after")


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
    from lrlbench.db import ConfigMismatchError

    try:
        return store.get_or_create_experiment(name, protocol.to_dict(), force=force,
                                              config_hash=protocol.config_hash())
    except ConfigMismatchError as e:
        raise UserError(f"{e}; use --force to accept the new settings, or another "
                        "--experiment name") from None


def _execute(store: Store, url: str, exp_id: int, name: str, protocol: Protocol,
             launch: Launch, cluster: RayCluster | None, deadline: float | None,
             methods: list[str] | None = None) -> None:
    from lrlbench.db import JobState
    from lrlbench.runner.executor import EXIT_CODES, outcome, run_local

    jobs = store.jobs(exp_id, methods)
    unfinished = [j for j in jobs if j.state in (JobState.PENDING, JobState.RUNNING)]
    if not unfinished:
        which = "this experiment" if methods is None else f"{', '.join(methods)} here"
        console.print(f"nothing to do: every job of {which} has finished")
        _summary(store, exp_id)
        raise typer.Exit(EXIT_CODES[outcome(jobs, interrupted=False)])  # 3 if some failed

    pinned = store.pin()
    checkpoints = checkpoint_dir(url, name, pinned.database_id, launch.checkpoints)
    launch.note_capped(len(unfinished))
    if cluster is None:
        result = run_local(url, exp_id, protocol, checkpoints,
                            launch.workers_for(len(unfinished)), console,
                            threads=launch.cpus_per_job, pinned=pinned, deadline=deadline,
                            methods=methods)
    else:
        result = cluster.run(url, exp_id, protocol, checkpoints, [j.id for j in unfinished],
                              console, cpus_per_job=launch.cpus_per_job, pinned=pinned,
                              deadline=deadline, methods=methods)
    if result == "store lost":
        # Leave without reading (that could create an empty file at its path) or closing its
        # connections: SQLite checkpoints on close, and an immutable -shm raises SIGBUS.
        sys.stdout.flush()
        os._exit(EXIT_CODES[result])
    _summary(store, exp_id)
    again = f"lrlbench resume --experiment {name}" + (
        "" if url == db_url(DEFAULT_DB) else f" --db {store.display_url}") + "".join(
        f" --algo {m}" for m in methods or ())
    if result == "interrupted":
        console.print(f"[yellow]stopped; continue with:[/] {again}", highlight=False)
    elif result == "drained":
        console.print(f"[yellow]drained:[/] the running jobs finished and no new one started; "
                      f"continue with: {again}", highlight=False)
    elif result == "incomplete":
        console.print(f"[red]incomplete:[/] jobs were left unfinished (a worker died); "
                      f"continue with: {again}", highlight=False)
    elif result == "failed":
        console.print(f"[red]some jobs failed[/] (lrlbench status shows why); rerun them with: "
                      f"{again} --retry-failed", highlight=False)
    if EXIT_CODES[result]:
        raise typer.Exit(EXIT_CODES[result])


def _summary(store: Store, exp_id: int) -> None:
    from lrlbench.db import JobState

    jobs = store.jobs(exp_id)
    counts = {s: sum(j.state == s for j in jobs) for s in (JobState.DONE, JobState.FAILED,
                                                             JobState.RUNNING, JobState.PENDING)}
    console.print(", ".join(f"{v} {k.value}" for k, v in counts.items() if v) or "no jobs")


# status's columns: (header, priority when the terminal is narrow: 0 never dropped, highest
# first); method, state, revision and error are never cut short
STATUS_COLUMNS = (("job", 0), ("method", 0), ("order", 2), ("seed", 1), ("state", 0),
                  ("revision", 0), ("task", 1), ("step", 3), ("steps/s", 4), ("ETA", 2),
                  ("heartbeat", 3), ("error", 0))


def status(
    experiment: ExperimentOption = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Table of an experiment's jobs: state, revision, progress, speed, ETA, heartbeat, error.

    A job's revision is that of the attempt that finished it (while unfinished, of its latest
    claim): short sha, `+dirty` for an uncommitted tree, 'unknown' before lrlbench recorded it.
    The table fits the terminal by leaving out low-priority columns (named under it).
    """
    from rich import box

    from lrlbench.report.render import Column, fitted
    from lrlbench.runner.display import worker_liveness

    store = _open(db_url(db), create=False, writable=False)
    found = _named_experiment(store, experiment)
    provenance = {j.id: j.provenance for j in store.result_jobs(found.id)}
    now = store.now()  # heartbeats were stamped on this clock, whichever host wrote them
    jobs = store.jobs(found.id)
    rows = [_status_row(j, found.steps_per_task, now, provenance.get(j.id)) for j in jobs]
    notes = [f"job {j.id}: {note}" for j in jobs if (note := worker_liveness(j, now))]
    if any(j.error and "\n" in j.error.strip() for j in jobs):
        notes.append("error: the first line of each message (the whole traceback is in the "
                     "database's jobs.error)")
    columns = [Column(h, p, "right" if h in ("job", "seed", "step", "steps/s") else "left",
                   wrap=h == "error") for h, p in STATUS_COLUMNS]
    console.print(fitted(f"experiment {found.name}", columns, [(None, rows)], notes,
                         console.width, hint="a wider terminal shows them, e.g. COLUMNS=200",
                         borders=box.HEAVY_HEAD))
    _summary(store, found.id)


def _status_row(j: JobRow, steps: int, now: datetime, prov: AttemptProvenance | None
                ) -> list[str]:
    """One job's cells, in STATUS_COLUMNS' order."""
    from lrlbench.db import JobState

    k = len(j.order)
    eta = "-"
    if j.state == JobState.RUNNING and j.steps_per_s:
        eta = f"{(steps * k - (j.step or 0)) / j.steps_per_s / 60:.0f} min"
    beat = "-"
    if j.heartbeat_at is not None:
        beat = f"{(now - j.heartbeat_at).total_seconds():.0f} s ago"
    task = f"{min(j.task_index + 1, k)}/{k}" if j.state != JobState.PENDING else f"0/{k}"
    return [str(j.id), j.method, j.order_id, str(j.seed), j.state.value,
            "-" if prov is None else prov.revision, task, str(j.step or 0),
            f"{j.steps_per_s or 0:.0f}", eta, beat,
            j.error.strip().splitlines()[0] if j.error and j.error.strip() else ""]
