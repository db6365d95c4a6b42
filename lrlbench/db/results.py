"""Result queries: what an experiment's jobs computed, read without ever writing.

The rules every reader shares live here and nowhere else:
- *latest wins*: when an initial or final evaluation (job, i, j) was written more than once
  (a resumed attempt re-evaluating a task), the row at the latest global step, then the latest
  written, is the one that counts; `read_results` applies it in its query;
- *a job's provenance* is that of the attempt that finished it (for an unfinished job, of its
  latest claim; None for a job never claimed);
- *the experiment* is the one named, else the latest (`experiments.find_experiment`).

Reads go through the read-only connection (a plain BEGIN on SQLite), so a report taken while
workers write never waits for, or blocks, their write lock.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import Connection, Select, String, and_, func, select, type_coerce

from lrlbench.db.connection import Database
from lrlbench.db.experiments import ExperimentRow, find_experiment
from lrlbench.db.models import (
    Attempt,
    EvalKind,
    Evaluation,
    Job,
    JobState,
    PolicyDrift,
    TrainLog,
)
from lrlbench.db.provenance import AttemptProvenance
from lrlbench.db.queue import PROVENANCE_COLUMNS, EvalRow, TrainRow, provenance_of


@dataclass(frozen=True)
class StoredEvaluation(EvalRow):
    job_id: int
    created_at: datetime


@dataclass(frozen=True)
class StoredTrainRow(TrainRow):
    job_id: int


@dataclass(frozen=True)
class ResultJob:
    """A job as results see it. `provenance`: of the attempt that finished it (of the latest
    claim while unfinished); all fields None when recorded before schema 3 (unknown); None
    when the job was never claimed."""

    id: int
    method: str
    order_id: str
    order: tuple[str, ...]
    seed: int
    state: JobState
    provenance: AttemptProvenance | None
    cost: JobCost
    drift: tuple[tuple[int, float, float], ...] = ()
    """(task index, KL, action distance) of each past task's policy (`runner.drift`)."""


@dataclass(frozen=True)
class JobCost:
    """What a job cost over all its attempts (schema 4; None: unknown, e.g. still running or
    run before schema 4): wall time summed over the attempts that recorded it, the job's own
    steps (its position: all of them once done), peak resident memory the attempts' maximum,
    and the bytes the method keeps."""

    wall_s: float | None
    steps: int
    peak_rss_bytes: int | None
    method_bytes: int | None

    @property
    def steps_per_s(self) -> float | None:
        """The job's steps per second of its attempts' wall time: what a step of this job
        cost, so work an interrupted attempt lost (redone, or thrown away with a checkpoint
        that could not be used) counts against it rather than inflating the pace."""
        return self.steps / self.wall_s if self.wall_s and self.steps else None


@dataclass(frozen=True)
class Finals:
    """End-of-task arrays of n jobs, padded to their largest K: p[n, i, j] and success (n, K, K),
    the initial b[n, j] and its success (n, K), which cells were written (n, K, K), and task ids
    (n, K), where NaN (and '') mark what was not evaluated (yet) or lies beyond a job's own K."""

    job_ids: np.ndarray
    p: np.ndarray
    success: np.ndarray
    initial: np.ndarray
    written: np.ndarray
    task_ids: np.ndarray
    initial_success: np.ndarray
    p_std: np.ndarray
    """The within-evaluation std of each p[i, j] over its episodes (n, K, K)."""

    def take(self, job_ids: Sequence[int] | np.ndarray) -> Finals:
        """The rows of these jobs, in this order, trimmed to their largest K."""
        rows = np.searchsorted(self.job_ids, job_ids)
        k = int((self.task_ids[rows] != "").sum(axis=1).max()) if len(rows) else 0
        return Finals(self.job_ids[rows], self.p[rows, :k, :k], self.success[rows, :k, :k],
                      self.initial[rows, :k], self.written[rows, :k, :k],
                      self.task_ids[rows, :k], self.initial_success[rows, :k],
                      self.p_std[rows, :k, :k])


@dataclass(frozen=True)
class Curves:
    """Periodic evaluations (during task i, on the task at position j) as columns."""

    job_id: np.ndarray
    i: np.ndarray
    j: np.ndarray
    step: np.ndarray
    mean_return: np.ndarray
    success: np.ndarray
    std_return: np.ndarray
    """Within-evaluation std over the evaluation's episodes."""


@dataclass(frozen=True)
class ExperimentResults:
    experiment: ExperimentRow
    jobs: list[ResultJob]  # by id
    finals: Finals  # one row per job, in `jobs` order
    curves: Curves | None  # None unless asked for


def read_results(db: Database, experiment: str | None = None, *, curves: bool = True
                 ) -> ExperimentResults:
    """Every job of `experiment` (default: the latest), its final and initial evaluations
    (latest wins) and, with `curves`, its periodic ones, in one read transaction.

    Periodic evaluations are 15 of every 16 rows at the paper's scale and only learning curves
    read them: curves=False leaves them out.
    """
    found = find_experiment(db, experiment)
    with db.reader.begin() as conn:
        jobs = _jobs(conn, found.id)
        ends = _fetch(conn, _ends_query(found.id))
        periodic = _fetch(conn, _curves_query(found.id)) if curves else None
    return ExperimentResults(found, jobs, _finals(jobs, ends),
                             None if periodic is None else _curves(periodic))


def result_jobs(db: Database, experiment_id: int) -> list[ResultJob]:
    """The experiment's jobs with their provenance, by id."""
    with db.reader.begin() as conn:
        return _jobs(conn, experiment_id)


def final_matrices(db: Database, experiment_id: int) -> dict[int, np.ndarray]:
    """p[i, j] (K, K) of every job of the experiment, by job id; NaN where not written yet."""
    with db.reader.begin() as conn:
        jobs = _jobs(conn, experiment_id)
        finals = _finals(jobs, _fetch(conn, _ends_query(experiment_id)))
    return {job.id: finals.p[n, :len(job.order), :len(job.order)]
            for n, job in enumerate(jobs)}


def evaluations(db: Database, *, experiment_id: int | None = None, job_id: int | None = None,
                kind: EvalKind | None = None) -> list[StoredEvaluation]:
    """Every evaluation row of one experiment or one job (exactly one of the two), by job then
    time, duplicates included."""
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
    with db.reader.begin() as conn:
        rows = conn.execute(stmt).all()
    return [StoredEvaluation(r.kind, r.trained_task_index, r.eval_task_index, r.eval_task_id,
                             r.global_step, r.mean_return, r.std_return, r.success_rate,
                             r.n_episodes, r.job_id, r.created_at) for r in rows]


def train_log(db: Database, experiment_id: int) -> list[StoredTrainRow]:
    """Every training-log row of the experiment's jobs, by job then step (for exports)."""
    stmt = (select(TrainLog.job_id, TrainLog.global_step, TrainLog.task_index,
                   TrainLog.metrics_json)
            .join(Job, Job.id == TrainLog.job_id).where(Job.experiment_id == experiment_id)
            .order_by(TrainLog.job_id, TrainLog.global_step))
    with db.reader.begin() as conn:
        return [StoredTrainRow(r.global_step, r.task_index, json.loads(r.metrics_json),
                               r.job_id) for r in conn.execute(stmt)]


def _jobs(conn: Connection, experiment_id: int) -> list[ResultJob]:
    """Jobs joined to the attempt that holds (or finished) them: `jobs.attempt` is the fence,
    so the attempt that wrote the job's final state is the one numbered so."""
    columns = [getattr(Attempt, c) for c in PROVENANCE_COLUMNS]
    stmt = (select(Job.id, Job.method, Job.order_id, Job.order_json, Job.seed, Job.state,
                   Job.method_bytes, Job.step, Job.attempt, *columns)
            .outerjoin(Attempt, and_(Attempt.job_id == Job.id, Attempt.attempt == Job.attempt))
            .where(Job.experiment_id == experiment_id).order_by(Job.id))
    mine = Attempt.job_id.in_(select(Job.id).where(Job.experiment_id == experiment_id))
    costs = {r.job_id: r for r in conn.execute(
        select(Attempt.job_id, func.sum(Attempt.wall_s).label("wall_s"),
               func.max(Attempt.peak_rss_bytes).label("peak_rss"))
        .where(mine).group_by(Attempt.job_id))}
    drift: dict[int, list[tuple[int, float, float]]] = {}
    for d in conn.execute(select(PolicyDrift.job_id, PolicyDrift.task_index, PolicyDrift.kl,
                                 PolicyDrift.action_distance)
                          .where(PolicyDrift.job_id.in_(select(Job.id).where(
                              Job.experiment_id == experiment_id)))
                          .order_by(PolicyDrift.job_id, PolicyDrift.task_index)):
        drift.setdefault(d.job_id, []).append((d.task_index, d.kl, d.action_distance))
    jobs = []
    for r in conn.execute(stmt):
        c = costs.get(r.id)
        cost = JobCost(c.wall_s if c else None, r.step, c.peak_rss if c else None,
                       r.method_bytes)
        jobs.append(ResultJob(r.id, r.method, r.order_id, tuple(json.loads(r.order_json)),
                              r.seed, r.state, provenance_of(r[9:]) if r.attempt else None,
                              cost, tuple(drift.get(r.id, ()))))
    return jobs


def _of_experiment(experiment_id: int) -> Any:
    return Evaluation.job_id.in_(select(Job.id).where(Job.experiment_id == experiment_id))


def _ends_query(experiment_id: int) -> Select[Any]:
    """Initial and final rows, one per (job, kind, i, j): the latest written wins."""
    latest_first = func.row_number().over(
        partition_by=(Evaluation.job_id, Evaluation.kind, Evaluation.trained_task_index,
                      Evaluation.eval_task_index),
        order_by=(Evaluation.global_step.desc(), Evaluation.id.desc()))
    ranked = (select(Evaluation.job_id, type_coerce(Evaluation.kind, String).label("kind"),
                     Evaluation.trained_task_index.label("i"),
                     Evaluation.eval_task_index.label("j"), Evaluation.mean_return,
                     Evaluation.success_rate, Evaluation.std_return, latest_first.label("rank"))
              .where(_of_experiment(experiment_id),
                     Evaluation.kind.in_([EvalKind.INITIAL, EvalKind.FINAL]))
              .subquery())
    return (select(ranked.c.job_id, ranked.c.kind, ranked.c.i, ranked.c.j,
                   ranked.c.mean_return, ranked.c.success_rate, ranked.c.std_return)
            .where(ranked.c.rank == 1))


def _curves_query(experiment_id: int) -> Select[Any]:
    return (select(Evaluation.job_id, Evaluation.trained_task_index, Evaluation.eval_task_index,
                   Evaluation.global_step, Evaluation.mean_return, Evaluation.success_rate,
                   Evaluation.std_return)
            .where(_of_experiment(experiment_id), Evaluation.kind == EvalKind.PERIODIC)
            .order_by(Evaluation.job_id, Evaluation.global_step, Evaluation.id))


def _fetch(conn: Connection, stmt: Select[Any]) -> list[tuple[Any, ...]]:
    """Rows as DB-API tuples: skipping SQLAlchemy's per-row Result objects halves the time at
    10⁵ rows. The compiled text runs on the DB-API cursor of the same connection, so inside
    the transaction the caller began, and every query sees one snapshot."""
    sql = str(stmt.compile(dialect=conn.dialect, compile_kwargs={"literal_binds": True}))
    cursor = conn.connection.cursor()
    try:
        cursor.execute(sql)
        return cursor.fetchall()
    finally:
        cursor.close()


def _finals(jobs: list[ResultJob], rows: list[tuple[Any, ...]]) -> Finals:
    n, k = len(jobs), max((len(j.order) for j in jobs), default=0)
    ids = np.array([j.id for j in jobs], dtype=np.int64)
    p, success = np.full((n, k, k), np.nan), np.full((n, k, k), np.nan)
    p_std = np.full((n, k, k), np.nan)
    initial, written = np.full((n, k), np.nan), np.zeros((n, k, k), bool)
    initial_success = np.full((n, k), np.nan)
    task_ids = np.full((n, k), "", dtype=object)
    for row, job in enumerate(jobs):
        task_ids[row, :len(job.order)] = job.order
    if rows:
        job_id, kind, i, j, mean_return, success_rate, std_return = (
            np.asarray(c) for c in zip(*rows, strict=True))
        at = np.searchsorted(ids, job_id.astype(np.int64))
        i, j = i.astype(np.int64), j.astype(np.int64)
        final = kind == EvalKind.FINAL.value
        cells = (at[final], i[final], j[final])
        p[cells] = mean_return[final].astype(float)
        success[cells] = success_rate[final].astype(float)
        p_std[cells] = std_return[final].astype(float)
        written[cells] = True
        initial[at[~final], j[~final]] = mean_return[~final].astype(float)
        initial_success[at[~final], j[~final]] = success_rate[~final].astype(float)
    return Finals(ids, p, success, initial, written, task_ids, initial_success, p_std)


def _curves(rows: list[tuple[Any, ...]]) -> Curves:
    if not rows:
        empty = np.zeros(0, np.int64)
        return Curves(empty, empty, empty, empty, np.zeros(0), np.zeros(0), np.zeros(0))
    job_id, i, j, step, mean_return, success, std_return = zip(*rows, strict=True)
    return Curves(np.asarray(job_id, np.int64), np.asarray(i, np.int64),
                  np.asarray(j, np.int64), np.asarray(step, np.int64),
                  np.asarray(mean_return, float), np.asarray(success, float),
                  np.asarray(std_return, float))
