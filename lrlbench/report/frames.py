"""The results database → pandas: one experiment's jobs and evaluations, read in two queries.

Reports read through the Store's read-only connection (a plain BEGIN), so a report taken while
workers write never waits for, or blocks, their write lock. Nothing here writes: a missing
SQLite file is reported, not created.

Conventions. A job is *complete* when it is done and has all K × K final evaluations; only
complete jobs have a p[K−1] row, so only they enter the table and Figs. 2 and 4. Running and
pending jobs are *unfinished*: Fig. 3 and the matrix draw them as far as they got, labelled
incomplete. Failed jobs enter nothing. When a final evaluation (i, j) was written twice, the one
at the latest global step wins, as in `Store.p_matrix`. The x position of an evaluation on the
training axis is its global step, except that the final evaluation after task i is placed at
(i + 1) · steps_per_task and the initial one at 0: a method that never trains (random) records
global step 0 for every evaluation.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from sqlalchemy import String, select, type_coerce
from sqlalchemy import exc as sa_exc
from sqlalchemy.engine import make_url

from lrlbench.db.models import EvalKind, Evaluation, Job, JobState
from lrlbench.db.store import DatabaseError, Store, UnknownExperimentError

REFERENCES = ("oracle", "random")  # the upper and lower references of Fig. 2
UNREGISTERED = "other"  # the category of a method this lrlbench no longer registers


class ReportError(Exception):
    """Nothing (or nothing sensible) can be reported; the message is one line for the CLI."""


@dataclass(frozen=True)
class Finals:
    """End-of-task arrays of n runs: p and success (n, K, K), initial b (n, K), task ids (n, K)."""

    p: np.ndarray
    success: np.ndarray
    initial: np.ndarray
    task_ids: np.ndarray


@dataclass(frozen=True)
class Results:
    """One experiment's jobs (indexed by job id) and evaluations, possibly a selection of them.

    `jobs` columns: method, category, order_id, order (tuple of task ids), seed, state, k,
    complete. `evaluations` columns: job_id, kind, i (trained position, −1 initial), j
    (evaluated position), task_id, step (global step), x (position on the training axis),
    mean_return, success_rate.
    """

    experiment: str
    steps_per_task: int
    categories: tuple[str, ...]
    jobs: pd.DataFrame
    evaluations: pd.DataFrame

    def select(self, methods: Sequence[str] | None = None, order_id: str | None = None
               ) -> Results:
        """The jobs of these methods (all if None) and this order (all if None)."""
        keep = pd.Series(True, index=self.jobs.index)
        if methods:
            present = set(self.jobs.method)
            missing = [m for m in methods if m not in present]
            if missing:
                raise ReportError(f"no jobs of method {', '.join(map(repr, missing))} in "
                                  f"experiment {self.experiment!r}; it has: "
                                  f"{', '.join(self.methods())}")
            keep &= self.jobs.method.isin(list(methods))
        if order_id is not None:
            orders = self.orders()
            if order_id not in orders:
                raise ReportError(f"no jobs with order {order_id!r} in experiment "
                                  f"{self.experiment!r}; orders: {', '.join(orders)}")
            keep &= self.jobs.order_id == order_id
        jobs = self.jobs[keep]
        if jobs.empty:  # both exist, never together
            raise ReportError(f"no jobs of {', '.join(methods or [])} with order {order_id!r} "
                              f"in experiment {self.experiment!r}")
        evaluations = self.evaluations[self.evaluations.job_id.isin(jobs.index)]
        return replace(self, jobs=jobs, evaluations=evaluations)

    def only(self, job_ids: np.ndarray) -> Results:
        """These jobs (a subset of the selection) and their evaluations."""
        return replace(self, jobs=self.jobs.loc[job_ids],
                       evaluations=self.evaluations[self.evaluations.job_id.isin(job_ids)])

    def methods(self) -> list[str]:
        """Methods present, by category (registry order), then in the order of their first job."""
        rank = {c: n for n, c in enumerate(self.categories)}
        first = self.jobs.drop_duplicates("method")
        pairs = sorted(zip(first.category.map(rank), first.method, strict=True),
                       key=lambda pair: pair[0])
        return [method for _, method in pairs]

    def category(self, method: str) -> str:
        return str(self.jobs.category[self.jobs.method == method].iloc[0])

    def orders(self) -> list[str]:
        """Order ids in the order their first job was added."""
        return list(dict.fromkeys(self.jobs.order_id))

    def order_tasks(self, order_id: str) -> tuple[str, ...]:
        return self.jobs.order[self.jobs.order_id == order_id].iloc[0]

    def k(self) -> int:
        """The number of tasks every selected job has; mixed K cannot share a table or a figure."""
        ks = self.jobs.k.unique()
        if len(ks) == 1:
            return int(ks[0])
        parts = []
        for k, group in self.jobs.groupby("k"):
            methods = ", ".join(f"{m} ×{n}" for m, n in group.method.value_counts().items())
            parts.append(f"K={k} ({methods})")
        raise ReportError(f"experiment {self.experiment!r} mixes runs with different numbers of "
                          f"tasks: {'; '.join(parts)}; P is not comparable across K, so report "
                          f"them separately (--algo, --order)")

    def complete_ids(self) -> np.ndarray:
        return self.jobs.index[self.jobs.complete].to_numpy()

    def drawable_ids(self) -> np.ndarray:
        """Complete and unfinished jobs: everything but failed ones."""
        return self.jobs.index[self.jobs.state != JobState.FAILED].to_numpy()

    def exclusion_note(self, *, partial: bool) -> str | None:
        """Which jobs a report leaves out (partial=False: every job that is not complete) or
        draws as incomplete (partial=True: running and pending ones), per method and state."""
        jobs = self.jobs[~self.jobs.complete]
        if jobs.empty:
            return None
        state = jobs.state.where(jobs.state != JobState.DONE, "missing evaluations")

        def describe(mask: np.ndarray) -> str:
            counts = pd.DataFrame({"method": jobs.method[mask], "state": state[mask]})
            per_method = counts.groupby("method", sort=False).state.value_counts(sort=False)
            by_method: dict[str, list[str]] = {}
            for (method, what), n in per_method.items():
                by_method.setdefault(str(method), []).append(f"{n} {what}")
            return "; ".join(f"{m}: {', '.join(v)}" for m, v in by_method.items())

        failed = (jobs.state == JobState.FAILED).to_numpy()
        if not partial:
            return (f"{len(jobs)} of {len(self.jobs)} jobs not complete and excluded "
                    f"({describe(np.ones(len(jobs), bool))})")
        notes = []
        if (~failed).any():
            notes.append(f"{int((~failed).sum())} unfinished job(s) drawn as far as they got "
                         f"({describe(~failed)})")
        if failed.any():
            notes.append(f"{int(failed.sum())} failed job(s) excluded ({describe(failed)})")
        return "; ".join(notes)

    def finals(self, job_ids: np.ndarray) -> Finals:
        """p, success and initial arrays of these jobs; NaN where not evaluated (yet)."""
        k = self.k()
        n = len(job_ids)
        ev = self.evaluations
        rows = pd.Index(job_ids).get_indexer(ev.job_id)
        p = np.full((n, k, k), np.nan)
        success = np.full((n, k, k), np.nan)
        initial = np.full((n, k), np.nan)
        final = ((ev.kind == EvalKind.FINAL).to_numpy()) & (rows >= 0)
        at = (rows[final], ev.i.to_numpy()[final], ev.j.to_numpy()[final])
        p[at] = ev.mean_return.to_numpy()[final]
        success[at] = ev.success_rate.to_numpy()[final]
        first = ((ev.kind == EvalKind.INITIAL).to_numpy()) & (rows >= 0)
        initial[rows[first], ev.j.to_numpy()[first]] = ev.mean_return.to_numpy()[first]
        task_ids = np.array([list(o) for o in self.jobs.order.loc[job_ids]], dtype=object)
        return Finals(p, success, initial, task_ids.reshape(n, k))


def open_store(url: str) -> Store:
    """A Store on an existing lrlbench database; a missing or empty one is a ReportError."""
    parsed = make_url(url) if "://" in url else None
    if parsed is not None and parsed.get_backend_name() == "sqlite":
        database = parsed.database or ""
        if database and database != ":memory:" and not database.startswith("file:") \
                and not Path(database).exists():
            raise ReportError(f"no database at {database}; results are written by lrlbench run "
                              f"(or pass --db)")
    try:
        store = Store(url)
        store.check_version()
        store.experiment_names()
    except DatabaseError as e:
        raise ReportError(str(e)) from None
    except sa_exc.DBAPIError:
        raise ReportError(f"{url} holds no lrlbench results (no tables yet); results are "
                          f"written by lrlbench run") from None
    return store


def load_results(url: str, experiment: str | None = None, *, periodic: bool = True) -> Results:
    """Every job and evaluation of `experiment` (default: the latest one) in the database.

    Periodic evaluations are 15 of every 16 rows at the paper's scale and only Fig. 3 reads
    them: periodic=False leaves them out.
    """
    store = open_store(url)
    try:
        name = experiment or store.latest_experiment()
        if name is None:
            raise ReportError(f"no experiments in {url}; start one with lrlbench run")
        try:
            exp_id = store.experiment_id(name)
        except UnknownExperimentError as e:
            raise ReportError(str(e)) from None
        steps_per_task = int(store.experiment_config(exp_id)["sac"]["steps_per_task"])
        jobs, evaluations = _read(store, exp_id, periodic)
    finally:
        store.close()
    if jobs.empty:
        raise ReportError(f"experiment {name!r} has no jobs")
    categories, by_method = _categories(jobs.method.unique())
    jobs["category"] = jobs.method.map(by_method)
    jobs["order"] = [tuple(json.loads(o)) for o in jobs.pop("order_json")]
    jobs["k"] = jobs.order.map(len)
    evaluations = _dedup_finals(evaluations)
    evaluations["x"] = _training_axis(evaluations, steps_per_task)
    is_final = evaluations.kind == EvalKind.FINAL
    n_final = evaluations[is_final].groupby("job_id").size().reindex(jobs.index, fill_value=0)
    jobs["complete"] = (jobs.state == JobState.DONE) & (n_final == jobs.k ** 2)
    jobs = jobs[["method", "category", "order_id", "order", "seed", "state", "k", "complete"]]
    return Results(name, steps_per_task, categories, jobs, evaluations)


def _read(store: Store, exp_id: int, periodic: bool) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The two queries; enums come back as plain strings (no per-row Python enum objects)."""
    job_stmt = (select(Job.id.label("job_id"), Job.method, Job.order_id, Job.order_json, Job.seed,
                       type_coerce(Job.state, String).label("state"))
                .where(Job.experiment_id == exp_id).order_by(Job.id))
    eval_stmt = (select(Evaluation.job_id, type_coerce(Evaluation.kind, String).label("kind"),
                        Evaluation.trained_task_index.label("i"),
                        Evaluation.eval_task_index.label("j"),
                        Evaluation.eval_task_id.label("task_id"),
                        Evaluation.global_step.label("step"), Evaluation.mean_return,
                        Evaluation.success_rate)
                 .where(Evaluation.job_id.in_(select(Job.id).where(Job.experiment_id == exp_id)))
                 .order_by(Evaluation.job_id, Evaluation.global_step, Evaluation.id))
    if not periodic:
        eval_stmt = eval_stmt.where(Evaluation.kind != EvalKind.PERIODIC)
    with store._reader.connect() as conn:  # the Store's read-only (plain BEGIN) engine
        jobs = pd.read_sql(job_stmt, conn, index_col="job_id")
        # The big query skips SQLAlchemy's per-row Result objects (half its time at 10⁵ rows):
        # its compiled text runs on the DB-API cursor of the same connection, so inside the
        # transaction the jobs query began, and both queries see one snapshot.
        sql = str(eval_stmt.compile(dialect=conn.dialect,
                                    compile_kwargs={"literal_binds": True}))
        cursor = conn.connection.cursor()
        try:
            cursor.execute(sql)
            evaluations = pd.DataFrame.from_records(
                cursor.fetchall(), columns=[d[0] for d in cursor.description])
        finally:
            cursor.close()
    return jobs, evaluations


def _dedup_finals(ev: pd.DataFrame) -> pd.DataFrame:
    """Keep the latest (by global step, then write) final row per (job, i, j)."""
    final = ev.kind == EvalKind.FINAL
    dup = ev[final].duplicated(["job_id", "i", "j"], keep="last")
    return ev.drop(index=dup.index[dup.to_numpy()]).reset_index(drop=True)


def _training_axis(ev: pd.DataFrame, steps_per_task: int) -> np.ndarray:
    x = ev.step.to_numpy(dtype=np.int64).copy()
    final = (ev.kind == EvalKind.FINAL).to_numpy()
    x[final] = (ev.i.to_numpy()[final] + 1) * steps_per_task
    x[(ev.kind == EvalKind.INITIAL).to_numpy()] = 0
    return x


def _categories(methods: Sequence[str]) -> tuple[tuple[str, ...], dict[str, str]]:
    """Each method's category from the registry (imported here: it loads torch)."""
    from lrlbench.methods.registry import CATEGORIES, available

    known = available()
    return (*CATEGORIES, UNREGISTERED), {
        m: known[m].category if m in known else UNREGISTERED for m in methods}
