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

Two kinds of job are not lifelong runs. *Reference runs* (method "reference", one task each,
single-task SAC from scratch) are left out of every selection unless asked for by name; the
learning report and Continual World's FT read them (`reference_runs`). The *multitask* upper
bound trains all K tasks jointly: its p matrix has one row (i = 0), so it is complete with K
final evaluations and `final_rows` reads its row 0 where other jobs' last row is read.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from lrlbench.db import JobState, StoreError, open_store
from lrlbench.db.provenance import mixture_note
from lrlbench.db.results import Curves, Finals, ResultJob, read_results

REFERENCES = ("oracle", "random")  # the upper and lower references of Fig. 2
UNREGISTERED = "other"  # the category of a method this lrlbench no longer registers
REFERENCE_RUN, MULTITASK = "reference", "multitask"  # the runner's special jobs
THRESHOLD = 900.0  # the paper's "solved" return: what counts as learned
SPECIAL = {MULTITASK: "upper bound", REFERENCE_RUN: "reference run"}  # their categories


class ReportError(Exception):
    """Nothing (or nothing sensible) can be reported; the message is one line for the CLI."""


@dataclass(frozen=True)
class Results:
    """One experiment's jobs (indexed by job id) and results, possibly a selection of them.

    `jobs` columns: method, category, order_id, order (tuple of task ids), seed, state, k,
    complete, provenance (of the attempt that finished the job; None: never claimed). `ends`
    holds the end-of-task arrays of every job of the experiment, `curves` the periodic
    evaluations when they were read, `protocol` and `protocol_hash` the experiment's stored
    config and its hash (what a comparison of two result sets checks).
    """

    experiment: str
    steps_per_task: int
    categories: tuple[str, ...]
    jobs: pd.DataFrame
    ends: Finals
    curves: Curves | None
    protocol: dict[str, Any] = field(default_factory=dict)  # the experiment's stored config
    protocol_hash: str = ""

    def select(self, methods: Sequence[str] | None = None, order_id: str | None = None
               ) -> Results:
        """The jobs of these methods (all but reference runs if None) and this order (all if
        None)."""
        keep = pd.Series(True, index=self.jobs.index)
        if not methods:
            keep &= self.jobs.method != REFERENCE_RUN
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
        if self.jobs.empty:
            raise ReportError(f"experiment {self.experiment!r} has no jobs")
        if jobs.empty and not methods and order_id is None:
            raise ReportError(f"experiment {self.experiment!r} has only reference runs; read "
                              f"them with --learning, --calibrate or --fig learning")
        if jobs.empty:  # both exist, never together
            which = f"of {', '.join(methods)} " if methods else "but reference runs "
            raise ReportError(f"no jobs {which}with order {order_id!r} in experiment "
                              f"{self.experiment!r}")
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

    def run_performance(self) -> dict[str, np.ndarray]:
        """P_final of every complete run of the selection, by method (registry order)."""
        complete = self.complete()
        finals = complete.finals()
        last, _ = complete.final_rows(finals)
        owner = complete.jobs.method.to_numpy()
        return {m: last[owner == m].mean(axis=-1) for m in complete.methods()}

    def reference_runs(self) -> Results:
        """The reference runs (single-task SAC), any order; a ReportError when there are none."""
        if REFERENCE_RUN not in set(self.jobs.method):
            raise ReportError(f"no reference runs in experiment {self.experiment!r}; add them "
                              f"with lrlbench run --algo reference")
        return replace(self, jobs=self.jobs[self.jobs.method == REFERENCE_RUN])

    def random_returns(self) -> pd.Series | None:
        """Per task id, the complete `random` runs' mean final return (the lower reference of
        normalised scores); None when the experiment has none."""
        randoms = self.jobs.index[(self.jobs.method == "random") & self.jobs.complete]
        if not randoms.size:
            return None
        finals = self.ends.take(randoms.to_numpy())
        last, _ = self.final_rows(finals)
        return pd.Series(last.ravel(), index=finals.task_ids.ravel()).groupby(level=0).mean()

    def final_rows(self, finals: Finals) -> tuple[np.ndarray, np.ndarray]:
        """Returns and success (n, K) at the end of each job of `finals`: the last row of p,
        row 0 for the multitask upper bound (its only row)."""
        single = (self.jobs.method.loc[finals.job_ids] == MULTITASK).to_numpy()
        row = np.where(single, 0, finals.p.shape[-1] - 1)
        n = np.arange(len(row))
        return finals.p[n, row], finals.success[n, row]

    def evaluation_points(self, finals: Finals) -> np.ndarray:
        """(n, points, K) returns at every evaluation point of each job of `finals` (initial,
        every periodic one, every final one), NaN-padded: what P_best chooses from."""
        blocks = [finals.initial[:, None, :], finals.p]
        c = self.curves
        if c is not None and c.job_id.size:
            mine = np.isin(c.job_id, finals.job_ids)
            frame = pd.DataFrame({"n": np.searchsorted(finals.job_ids, c.job_id[mine]),
                                  "i": c.i[mine], "step": c.step[mine], "j": c.j[mine],
                                  "v": c.mean_return[mine]})
            wide = frame.groupby(["n", "i", "step", "j"]).v.last().unstack("j")
            if not wide.empty:
                rows = wide.index.get_level_values("n").to_numpy()
                point = wide.groupby(level="n").cumcount().to_numpy()
                periodic = np.full((len(finals.job_ids), point.max() + 1, finals.p.shape[-1]),
                                   np.nan)
                periodic[rows[:, None], point[:, None], wide.columns.to_numpy()[None, :]] = (
                    wide.to_numpy())
                blocks.append(periodic)
        return np.concatenate(blocks, axis=1)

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
        j (evaluated position), x (position on the training axis), mean_return, success,
        std_return (within the evaluation, over its episodes; NaN for initial rows)."""
        ends = self.ends.take(self.jobs.index.to_numpy())
        n, i, j = np.nonzero(ends.written)
        initial_n, initial_j = np.nonzero(~np.isnan(ends.initial))
        parts = [pd.DataFrame({"job_id": ends.job_ids[initial_n], "kind": "initial", "i": -1,
                               "j": initial_j, "x": 0,
                               "mean_return": ends.initial[initial_n, initial_j],
                               "success": ends.initial_success[initial_n, initial_j],
                               "std_return": np.nan}),
                 pd.DataFrame({"job_id": ends.job_ids[n], "kind": "final", "i": i, "j": j,
                               "x": (i + 1) * self.steps_per_task,
                               "mean_return": ends.p[n, i, j],
                               "success": ends.success[n, i, j],
                               "std_return": ends.p_std[n, i, j]})]
        if self.curves is not None:
            c = self.curves
            mine = np.isin(c.job_id, ends.job_ids)
            parts.append(pd.DataFrame({"job_id": c.job_id[mine], "kind": "periodic",
                                       "i": c.i[mine], "j": c.j[mine], "x": c.step[mine],
                                       "mean_return": c.mean_return[mine],
                                       "success": c.success[mine],
                                       "std_return": c.std_return[mine]}))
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
    expected = np.where(np.array(methods) == MULTITASK, k, k ** 2)  # multitask: one row
    jobs = pd.DataFrame({
        "method": methods, "category": [by_method[m] for m in methods],
        "order_id": [j.order_id for j in read.jobs], "order": [j.order for j in read.jobs],
        "seed": [j.seed for j in read.jobs], "state": [j.state.value for j in read.jobs], "k": k,
        "complete": (np.array([j.state == JobState.DONE for j in read.jobs], bool)
                     & (read.finals.written.sum(axis=(1, 2)) == expected)),
        "provenance": [j.provenance for j in read.jobs],
        "drift": [j.drift for j in read.jobs],
        **_costs_and_drift(read.jobs),
    }, index=pd.Index(read.finals.job_ids, name="job_id"))
    return Results(read.experiment.name, read.experiment.steps_per_task, categories, jobs,
                   read.finals, read.curves, read.experiment.config, read.experiment.config_hash)


def _costs_and_drift(jobs: Sequence[ResultJob]) -> dict[str, np.ndarray]:
    """Per job (NaN: unknown): wall hours and steps/s over its attempts, peak RSS (GiB), the
    method's kept bytes (MiB), and its past tasks' mean policy drift (KL, action distance)."""
    def value(x: float | None, scale: float = 1.0) -> float:
        return np.nan if x is None else x / scale

    return {
        "wall_h": np.array([value(j.cost.wall_s, 3600.0) for j in jobs]),
        "steps_per_s": np.array([value(j.cost.steps_per_s) for j in jobs]),
        "rss_gib": np.array([value(j.cost.peak_rss_bytes, 2.0**30) for j in jobs]),
        "memory_mib": np.array([value(j.cost.method_bytes, 2.0**20) for j in jobs]),
        "drift_kl": np.array([np.mean([kl for _, kl, _ in j.drift]) if j.drift else np.nan
                              for j in jobs]),
        "drift_action": np.array([np.mean([a for _, _, a in j.drift]) if j.drift else np.nan
                                  for j in jobs]),
    }


def _categories(methods: Sequence[str]) -> tuple[tuple[str, ...], dict[str, str]]:
    """Each method's category from the registry (imported here: it loads torch)."""
    from lrlbench.methods.registry import CATEGORIES, available

    known = available()
    order = (CATEGORIES[0], SPECIAL[MULTITASK], *CATEGORIES[1:], SPECIAL[REFERENCE_RUN],
             UNREGISTERED)
    return order, {m: SPECIAL.get(m) or (known[m].category if m in known else UNREGISTERED)
                   for m in methods}
