"""One experiment's results as the report needs them: jobs as a DataFrame, end-of-task arrays.

Everything is read through `lrlbench.db.results.read_results`, which owns the rules (the
experiment named or the latest, the latest of a twice-written evaluation wins, a job's
provenance); nothing here writes, and a missing SQLite file is reported, not created.

Conventions. A job is *complete* when it is done and has all K × K final evaluations; only
complete jobs have a p[K−1] row, so only they enter the table and Figs. 2 and 4. Running and
pending jobs are *unfinished*: Fig. 3 and the matrix draw them as far as they got, labelled
incomplete. Failed jobs enter nothing. The x position of an evaluation on the training axis
is its global step, except that the final evaluation after task i is placed at
(i + 1) · steps_per_task and the initial one at 0: a method that never trains (random) records
global step 0 for every evaluation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from lrlbench.db import JobState, StoreError, open_store
from lrlbench.db.provenance import mixture_note
from lrlbench.db.results import Curves, Finals, read_results

REFERENCES = ("oracle", "random")  # the upper and lower references of Fig. 2
UNREGISTERED = "other"  # the category of a method this lrlbench no longer registers


class ReportError(Exception):
    """Nothing (or nothing sensible) can be reported; the message is one line for the CLI."""


@dataclass(frozen=True)
class Results:
    """One experiment's jobs (indexed by job id) and results, possibly a selection of them.

    `jobs` columns: method, category, order_id, order (tuple of task ids), seed, state, k,
    complete, provenance (of the attempt that finished the job; None: never claimed). `ends`
    holds the end-of-task arrays of every job of the experiment, `curves` the periodic
    evaluations when they were read (for Fig. 3).
    """

    experiment: str
    steps_per_task: int
    categories: tuple[str, ...]
    jobs: pd.DataFrame
    ends: Finals
    curves: Curves | None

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
        return replace(self, jobs=jobs)

    def only(self, job_ids: np.ndarray) -> Results:
        """These jobs (a subset of the selection)."""
        return replace(self, jobs=self.jobs.loc[job_ids])

    def complete(self) -> Results:
        """The complete jobs of the selection; a ReportError (saying what is missing) if none."""
        ids = self.complete_ids()
        if ids.size == 0:
            note = self.exclusion_note(partial=False)
            raise ReportError(f"no complete job in experiment {self.experiment!r} yet"
                              + (f" ({note})" if note else ""))
        return self.only(ids)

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

    def finals(self, job_ids: np.ndarray | None = None) -> Finals:
        """End-of-task arrays of these jobs (default: the selection); NaN where not evaluated."""
        self.k()  # one K, or a ReportError
        return self.ends.take(self.jobs.index.to_numpy() if job_ids is None else job_ids)

    def provenance_note(self, *, strict: bool = False) -> str | None:
        """Where the selected jobs were computed by more than one revision, a dirty tree, or on
        different machines, devices or precisions: which, with job counts. strict: a
        ReportError instead (the caller is told before anything is written)."""
        note = mixture_note(p for p in self.jobs.provenance if p is not None)
        if note and strict:
            raise ReportError(f"--strict: the report would aggregate {note}; report them "
                              f"separately (--algo, --order) or rerun them on one setup")
        return note

    @property
    def evaluations(self) -> pd.DataFrame:
        """The selected jobs' evaluations, long: job_id, kind, i (trained position, −1 initial),
        j (evaluated position), x (position on the training axis), mean_return."""
        ends = self.ends.take(self.jobs.index.to_numpy())
        n, i, j = np.nonzero(ends.written)
        initial_n, initial_j = np.nonzero(~np.isnan(ends.initial))
        parts = [pd.DataFrame({"job_id": ends.job_ids[initial_n], "kind": "initial", "i": -1,
                               "j": initial_j, "x": 0,
                               "mean_return": ends.initial[initial_n, initial_j]}),
                 pd.DataFrame({"job_id": ends.job_ids[n], "kind": "final", "i": i, "j": j,
                               "x": (i + 1) * self.steps_per_task,
                               "mean_return": ends.p[n, i, j]})]
        if self.curves is not None:
            c = self.curves
            mine = np.isin(c.job_id, ends.job_ids)
            parts.append(pd.DataFrame({"job_id": c.job_id[mine], "kind": "periodic",
                                       "i": c.i[mine], "j": c.j[mine], "x": c.step[mine],
                                       "mean_return": c.mean_return[mine]}))
        return pd.concat(parts, ignore_index=True)


def load_results(url: str, experiment: str | None = None, *, periodic: bool = True) -> Results:
    """Every job of `experiment` (default: the latest) and its results. Periodic evaluations
    are read only with `periodic` (only Fig. 3 draws them)."""
    try:
        store = open_store(url, create=False)
        try:
            read = read_results(store, experiment, curves=periodic)
        finally:
            store.close()
    except StoreError as e:
        raise ReportError(str(e)) from None
    if not read.jobs:
        raise ReportError(f"experiment {read.experiment.name!r} has no jobs")
    methods = [j.method for j in read.jobs]
    categories, by_method = _categories(list(dict.fromkeys(methods)))
    k = np.array([len(j.order) for j in read.jobs])
    jobs = pd.DataFrame({
        "method": methods, "category": [by_method[m] for m in methods],
        "order_id": [j.order_id for j in read.jobs], "order": [j.order for j in read.jobs],
        "seed": [j.seed for j in read.jobs], "state": [j.state.value for j in read.jobs], "k": k,
        "complete": (np.array([j.state == JobState.DONE for j in read.jobs], bool)
                     & (read.finals.written.sum(axis=(1, 2)) == k ** 2)),
        "provenance": [j.provenance for j in read.jobs],
    }, index=pd.Index(read.finals.job_ids, name="job_id"))
    return Results(read.experiment.name, read.experiment.steps_per_task, categories, jobs,
                   read.finals, read.curves)


def _categories(methods: Sequence[str]) -> tuple[tuple[str, ...], dict[str, str]]:
    """Each method's category from the registry (imported here: it loads torch)."""
    from lrlbench.methods.registry import CATEGORIES, available

    known = available()
    return (*CATEGORIES, UNREGISTERED), {
        m: known[m].category if m in known else UNREGISTERED for m in methods}
