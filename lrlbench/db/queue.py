"""The job queue: jobs, claims with leases, the attempts history, and fenced idempotent writes.

Jobs. A worker claims a job with one atomic `UPDATE … RETURNING` and holds it by a lease that it
extends with `heartbeat`; a job whose lease ran out (its worker died) is claimed again by the next
worker. Every claim increments `jobs.attempt`, the fencing token: each later write names the
attempt it holds and is applied only while the job is `running` under that attempt, so a worker
that was only presumed dead (a "zombie") finds its writes refused and must stop. Every claim
also writes an `attempts` row: who took it, from which checkpoint, and what computed it.

Idempotence. Evaluation and train-log rows are inserted with "on conflict do nothing" against
their natural keys, so a batch replayed after a crash is stored once. An attempt that starts
(from scratch, or from a checkpoint at global step G) first discards what earlier attempts
wrote past its starting point (`start_attempt`): a resume on another machine or MuJoCo build
computes a different continuation, and keeping the first copy of each row would splice two
runs into one job's record.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import ColumnElement, Insert, and_, delete, func, insert, or_, select, update
from sqlalchemy.engine import Row

from lrlbench.db.connection import Database, SQLNow
from lrlbench.db.errors import IncompleteJobError
from lrlbench.db.models import (
    DRIFT_KEY,
    EVALUATION_KEY,
    JOB_KEY,
    TRAIN_LOG_KEY,
    Attempt,
    EvalKind,
    Evaluation,
    Experiment,
    Job,
    JobState,
    PolicyDrift,
    TrainLog,
)
from lrlbench.db.provenance import AttemptProvenance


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
    provenance: AttemptProvenance  # every field None: recorded before schema 3


PROVENANCE_COLUMNS = tuple(AttemptProvenance.__dataclass_fields__)


def provenance_of(values: Sequence[Any]) -> AttemptProvenance:
    """An attempt's provenance from its `PROVENANCE_COLUMNS`, selected in that order."""
    return AttemptProvenance(**dict(zip(PROVENANCE_COLUMNS, values, strict=True)))


def add_jobs(db: Database, experiment_id: int, specs: Sequence[JobSpec]) -> int:
    """Add the jobs not there yet (existing ones, whatever their state, are untouched);
    returns how many were added."""
    if not specs:
        return 0
    rows = [{"experiment_id": experiment_id, "method": s.method, "order_id": s.order_id,
             "order_json": json.dumps(list(s.order)), "seed": s.seed,
             "state": JobState.PENDING, "attempt": 0, "task_index": 0, "step": 0}
            for s in specs]
    stmt = (db.insert(Job).on_conflict_do_nothing(index_elements=list(JOB_KEY))
            .returning(Job.id))
    with db.engine.begin() as conn:
        return len(conn.execute(stmt, rows).all())


def claim_job(db: Database, experiment_id: int, worker: str, lease_seconds: float, *,
              job_id: int | None = None, device: str | None = None,
              precision: str | None = None, provenance: AttemptProvenance | None = None,
              methods: Sequence[str] | None = None) -> ClaimedJob | None:
    """Take the first job (by id; or job `job_id` only; or of `methods` only) that is pending
    or whose lease expired, in one statement, and record the attempt in the same transaction.

    The subquery picks a candidate, and the outer WHERE re-checks it, so two workers can never
    both take a job: SQLite serialises writers (BEGIN IMMEDIATE); PostgreSQL locks the row and
    lets other workers skip it (SELECT … FOR UPDATE SKIP LOCKED). The attempt records
    `provenance` (default: this process's, `AttemptProvenance.collect`) with the device and
    precision the caller resolved, else those of the experiment's config (`sac.device`,
    `sac.precision`).
    """
    now = db.sql_now()
    claimable = and_(Job.experiment_id == experiment_id,
                     or_(Job.state == JobState.PENDING,
                         and_(Job.state == JobState.RUNNING, Job.lease_expires_at < now)))
    if job_id is not None:
        claimable = and_(claimable, Job.id == job_id)
    if methods is not None:
        claimable = and_(claimable, Job.method.in_(methods))
    candidate = (select(Job.id).where(claimable).order_by(Job.id).limit(1)
                 .with_for_update(skip_locked=True).scalar_subquery())
    stmt = (update(Job).where(Job.id == candidate, claimable)
            .values(state=JobState.RUNNING, worker=worker, attempt=Job.attempt + 1,
                    lease_expires_at=db.later(now, lease_seconds),
                    heartbeat_at=now, started_at=now, finished_at=None, error=None)
            .returning(Job.id, Job.method, Job.order_id, Job.order_json, Job.seed,
                       Job.attempt, Job.checkpoint))
    with db.engine.begin() as conn:
        row = conn.execute(stmt).one_or_none()
        if row is None:
            return None
        prov = provenance or AttemptProvenance.collect()
        device, precision = device or prov.device, precision or prov.precision
        if device is None or precision is None:
            sac = json.loads(conn.scalar(select(Experiment.config_json).where(
                Experiment.id == experiment_id))).get("sac", {})
            device, precision = device or sac.get("device"), precision or sac.get("precision")
        prov = replace(prov, device=device, precision=precision)
        conn.execute(insert(Attempt).values(job_id=row.id, attempt=row.attempt, worker=worker,
                                            claimed_at=now, checkpoint=row.checkpoint,
                                            **asdict(prov)))
    return ClaimedJob(row.id, row.method, row.order_id, tuple(json.loads(row.order_json)),
                      row.seed, row.attempt, row.checkpoint)


def heartbeat(db: Database, job_id: int, attempt: int, *, task_index: int, step: int,
              steps_per_s: float, lease_seconds: float) -> bool:
    """Extend the lease and record progress; False: the job was taken over, stop writing."""
    now = db.sql_now()
    return _fenced_update(db, job_id, attempt, heartbeat_at=now,
                          lease_expires_at=db.later(now, lease_seconds), task_index=task_index,
                          step=step, steps_per_s=steps_per_s)


def set_checkpoint(db: Database, job_id: int, attempt: int, path: str | Path) -> bool:
    return _fenced_update(db, job_id, attempt, checkpoint=str(path), heartbeat_at=db.sql_now())


def finish_job(db: Database, job_id: int, attempt: int, *, error: str | None = None,
               rows: int | None = None, method_bytes: int | None = None) -> bool:
    """Mark the job failed with `error` (message and traceback), or done: only if its
    rows×K final evaluations are stored (`rows`: its p matrix's rows, K for a lifelong run of
    K tasks, 1 for a joint multi-task job), else it is marked failed saying so and
    IncompleteJobError is raised (a job marked done is never rerun, so a missing p[i, j]
    would stay missing)."""
    ended = {"finished_at": db.sql_now(), "lease_expires_at": None}
    if error is not None:
        return _fenced_update(db, job_id, attempt, state=JobState.FAILED, error=error, **ended)
    with db.engine.begin() as conn:
        order = conn.scalar(select(Job.order_json).where(_held(job_id, attempt)))
        if order is None:
            return False
        k = len(json.loads(order))
        n = k if rows is None else rows
        cells = (select(Evaluation.trained_task_index, Evaluation.eval_task_index)
                 .where(Evaluation.job_id == job_id, Evaluation.kind == EvalKind.FINAL,
                        Evaluation.trained_task_index.between(0, n - 1),
                        Evaluation.eval_task_index.between(0, k - 1)).distinct().subquery())
        stored = conn.scalar(select(func.count()).select_from(cells))
        missing = (f"job {job_id} ended with {stored} of its {n}×{k} final evaluations stored; "
                   "marked failed (`lrlbench resume --retry-failed` runs it again)")
        conn.execute(update(Job).where(_held(job_id, attempt)).values(
            state=JobState.DONE if stored == n * k else JobState.FAILED,
            error=None if stored == n * k else missing, method_bytes=method_bytes, **ended))
    if stored != n * k:
        raise IncompleteJobError(missing)
    return True


def release_job(db: Database, job_id: int, attempt: int) -> bool:
    """Put the job back to pending (e.g. on Ctrl-C); its checkpoint stays for the next claim."""
    return _fenced_update(db, job_id, attempt, state=JobState.PENDING, worker=None,
                          lease_expires_at=None)


def retry_failed(db: Database, experiment_id: int) -> int:
    """Failed jobs back to pending (their last error stays until claimed); returns how many."""
    with db.engine.begin() as conn:
        return conn.execute(update(Job).where(Job.experiment_id == experiment_id,
                                              Job.state == JobState.FAILED)
                            .values(state=JobState.PENDING, worker=None)).rowcount


def start_attempt(db: Database, job_id: int, attempt: int, global_step: int | None) -> bool:
    """Where this attempt really starts: from its checkpoint at `global_step`, or (None) from
    scratch (a claimed checkpoint may be missing, as on a fresh machine, or foreign), which its
    `attempts` row then says. Deletes the job's rows the attempt will write again: evaluations
    and train-log rows past that step (from scratch: all) and the policy drift (written last).
    A checkpoint at step G holds everything stored up to G, so exactly those rows stay. Fenced
    like every write; False (nothing changed) if fenced out."""
    with db.engine.begin() as conn:
        if conn.execute(update(Job).where(_held(job_id, attempt)).values(
                heartbeat_at=db.sql_now())).rowcount != 1:
            return False
        if global_step is None:
            conn.execute(update(Attempt).where(Attempt.job_id == job_id,
                                               Attempt.attempt == attempt)
                         .values(checkpoint=None))
        for table in (Evaluation, TrainLog):
            where = [table.job_id == job_id]
            if global_step is not None:
                where.append(table.global_step > global_step)
            conn.execute(delete(table).where(*where))
        conn.execute(delete(PolicyDrift).where(PolicyDrift.job_id == job_id))
    return True


def write_evaluations(db: Database, job_id: int, attempt: int, rows: Sequence[EvalRow]) -> bool:
    """Store one batch in one transaction; False (nothing written) if fenced out."""
    now = db.sql_now()
    values = [{**asdict(r), "job_id": job_id} for r in rows]
    return _fenced_insert(db, job_id, attempt, db.insert(Evaluation).values(created_at=now)
                          .on_conflict_do_nothing(index_elements=list(EVALUATION_KEY)),
                          values, now)


def write_drift(db: Database, job_id: int, attempt: int, rows: Sequence[Any]) -> bool:
    """Like `write_evaluations`, for each past task's policy drift (`runner.drift.DriftRow`:
    task_index, task_id, kl, action_distance, n_states)."""
    values = [{**asdict(r), "job_id": job_id} for r in rows]
    return _fenced_insert(db, job_id, attempt, db.insert(PolicyDrift)
                          .on_conflict_do_nothing(index_elements=list(DRIFT_KEY)),
                          values, db.sql_now())


def end_attempt(db: Database, job_id: int, attempt: int, *, wall_s: float, env_steps: int,
                peak_rss_bytes: int) -> None:
    """What this attempt cost, on its own `attempts` row (whatever became of the job): a
    resumed job's wall time is the sum over its attempts, its memory their maximum."""
    with db.engine.begin() as conn:
        conn.execute(update(Attempt).where(Attempt.job_id == job_id, Attempt.attempt == attempt)
                     .values(wall_s=wall_s, env_steps=env_steps, peak_rss_bytes=peak_rss_bytes))


def write_train_log(db: Database, job_id: int, attempt: int, rows: Sequence[TrainRow]) -> bool:
    """Like `write_evaluations`, for training metrics."""
    values = [{"job_id": job_id, "global_step": r.global_step, "task_index": r.task_index,
               "metrics_json": json.dumps(r.metrics, sort_keys=True)} for r in rows]
    return _fenced_insert(db, job_id, attempt, db.insert(TrainLog)
                          .on_conflict_do_nothing(index_elements=list(TRAIN_LOG_KEY)),
                          values, db.sql_now())


def jobs(db: Database, experiment_id: int, methods: Sequence[str] | None = None
         ) -> list[JobRow]:
    """The experiment's jobs by id (of `methods` only, if given)."""
    where = [Job.experiment_id == experiment_id]
    if methods is not None:
        where.append(Job.method.in_(methods))
    with db.reader.begin() as conn:
        rows = conn.execute(select(*Job.__table__.c).where(*where).order_by(Job.id)).all()
    return [_job_row(r) for r in rows]


def job(db: Database, job_id: int) -> JobRow:
    with db.reader.begin() as conn:
        row = conn.execute(select(*Job.__table__.c).where(Job.id == job_id)).one_or_none()
    if row is None:
        raise ValueError(f"no job with id {job_id}")
    return _job_row(row)


def attempts(db: Database, job_id: int) -> list[AttemptRow]:
    """Every claim of the job, oldest first."""
    columns = [getattr(Attempt, c) for c in PROVENANCE_COLUMNS]
    with db.reader.begin() as conn:
        rows = conn.execute(select(Attempt.attempt, Attempt.worker, Attempt.claimed_at,
                                   Attempt.checkpoint, *columns).where(Attempt.job_id == job_id)
                            .order_by(Attempt.attempt)).all()
    return [AttemptRow(*r[:4], provenance_of(r[4:])) for r in rows]


def _held(job_id: int, attempt: int) -> ColumnElement[bool]:
    """The fence: the job is still running under the caller's attempt."""
    return and_(Job.id == job_id, Job.attempt == attempt, Job.state == JobState.RUNNING)


def _fenced_update(db: Database, job_id: int, attempt: int, **values: Any) -> bool:
    with db.engine.begin() as conn:
        return conn.execute(update(Job).where(_held(job_id, attempt)).values(**values)
                            ).rowcount == 1


def _fenced_insert(db: Database, job_id: int, attempt: int, stmt: Insert,
                   values: list[dict[str, Any]], now: SQLNow) -> bool:
    """Check the job is still ours (touching heartbeat_at locks its row until commit), then
    insert, in one transaction, so a takeover cannot slip between check and write."""
    with db.engine.begin() as conn:
        if conn.execute(update(Job).where(_held(job_id, attempt)).values(heartbeat_at=now)
                        ).rowcount != 1:
            return False
        if values:
            conn.execute(stmt, values)
    return True


def _job_row(r: Row[Any]) -> JobRow:
    return JobRow(r.id, r.experiment_id, r.method, r.order_id, tuple(json.loads(r.order_json)),
                  r.seed, r.state, r.attempt, r.worker, r.lease_expires_at, r.heartbeat_at,
                  r.started_at, r.finished_at, r.task_index, r.step, r.steps_per_s, r.checkpoint,
                  r.error)
