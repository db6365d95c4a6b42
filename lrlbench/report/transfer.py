"""Continual World's forward transfer from the stored curves: each task's normalised training
curve in a lifelong run against the same task's reference runs (single-task SAC).

The curve of task j in a run is its return (or success) over task j's own training span, at
t = (x − j·S)/S ∈ [0, 1] (S steps per task): the evaluation before that training (the initial
one for j = 0, else the final one after task j − 1), the periodic ones during it and the final
one after it. A reference run's curve is its initial, periodic and final evaluations. AUC is
the trapezoid area over t (`metrics.normalised_auc`), FT_j = (AUC_j − AUC_j^ref)/(1 − AUC_j^ref)
with AUC_j^ref the mean over the reference seeds, and a run's FT is the mean over its tasks.

Basis (`BASES`): "return" (default: the paper measures returns, and success stays 0 for many
seeds at short budgets) normalises by task: 0 at the random reference (the mean final return
of the `random` runs on that task; without random runs, the reference runs' initial, untrained
evaluation), 1 at the reference runs' best return (each seed's highest, averaged over seeds),
clipped to [0, 1]. "success" uses the success rate as it is, Continual World's own basis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from lrlbench import metrics
from lrlbench.report.frames import REFERENCE_RUN, Results

BASES = ("return", "success")
DEFAULT_BASIS = "return"


@dataclass(frozen=True)
class Transfer:
    """Per-run FT (aligned to the job ids asked for; NaN where undefined) and its caveat."""

    ft: np.ndarray
    note: str | None


def task_curves(results: Results, job_ids: np.ndarray, basis: str) -> pd.DataFrame:
    """Each (job, position) curve over the task's own training: job_id, pos, task_id, t, y."""
    if basis not in BASES:
        raise ValueError(f"basis must be one of {BASES}, got {basis!r}")
    chosen = results.only(job_ids)
    ev = chosen.evaluations
    span = results.steps_per_task
    start = ((ev.kind == "initial") & (ev.j == 0)) | ((ev.kind == "final") & (ev.i == ev.j - 1))
    during = (ev.kind == "periodic") & (ev.i == ev.j)
    end = (ev.kind == "final") & (ev.i == ev.j)
    ev = ev[start | during | end]
    t = np.where(ev.kind.isin(["initial", "final"]) & (ev.i < ev.j), 0.0,
                 (ev.x - ev.j * span) / span)
    t = np.where((ev.kind == "final") & (ev.i == ev.j), 1.0, t)
    task_ids = chosen.jobs.order.loc[ev.job_id].to_numpy()
    return pd.DataFrame({"job_id": ev.job_id.to_numpy(), "pos": ev.j.to_numpy(),
                         "task_id": [o[j] for o, j in zip(task_ids, ev.j, strict=True)],
                         "t": np.clip(t, 0.0, 1.0),
                         "y": (ev.mean_return if basis == "return" else ev.success).to_numpy()}
                        ).sort_values(["job_id", "pos", "t"], kind="stable")


def curve_aucs(curves: pd.DataFrame) -> pd.Series:
    """AUC of each (job_id, pos) curve of normalised values `y`."""
    point = curves.groupby(["job_id", "pos"]).cumcount().to_numpy()
    keys = pd.MultiIndex.from_frame(curves[["job_id", "pos"]]).unique()
    row = keys.get_indexer(pd.MultiIndex.from_frame(curves[["job_id", "pos"]]))
    t = np.full((len(keys), point.max() + 1 if len(point) else 1), np.nan)
    y = t.copy()
    t[row, point], y[row, point] = curves.t.to_numpy(), curves.y.to_numpy()
    return pd.Series(metrics.normalised_auc(t, y), index=keys)


def forward_transfer(results: Results, job_ids: np.ndarray, basis: str = DEFAULT_BASIS
                     ) -> Transfer:
    """CW's FT of each of these runs against the experiment's complete reference runs."""
    missing = np.full(len(job_ids), np.nan)
    if REFERENCE_RUN not in set(results.jobs.method):
        return Transfer(missing, None)
    refs = results.reference_runs()
    ref_ids = refs.complete_ids()
    if ref_ids.size == 0:
        return Transfer(missing, "FT (Continual World) n/a: no reference run is complete yet")
    ref_curves = task_curves(results, ref_ids, basis)
    runs = task_curves(results, job_ids, basis)
    if basis == "return":
        low, high = _return_scale(results, ref_curves)
        for frame in (ref_curves, runs):
            frame["y"] = metrics.normalise(frame.y.to_numpy(), frame.task_id.map(low).to_numpy(),
                                           frame.task_id.map(high).to_numpy())
    ref_auc = curve_aucs(ref_curves)
    ref_task = ref_curves.drop_duplicates("job_id").set_index("job_id").task_id
    auc_ref = ref_auc.groupby(ref_task.loc[ref_auc.index.get_level_values("job_id")].to_numpy()
                              ).mean()
    auc = curve_aucs(runs)
    tasks = runs.drop_duplicates(["job_id", "pos"]).set_index(["job_id", "pos"]).task_id
    ft = metrics.cw_forward_transfer(auc.to_numpy(), tasks.loc[auc.index].map(auc_ref).to_numpy())
    per_run = pd.Series(ft, index=auc.index).groupby(level="job_id").mean(skipna=False)
    notes = []
    uncovered = sorted(set(tasks) - set(auc_ref.index))
    if uncovered:
        notes.append(f"no complete reference run for {', '.join(uncovered)}: FT n/a for runs "
                     f"with those tasks")
    seeds = set(refs.jobs.seed[refs.jobs.index.isin(ref_ids)])
    other = sorted(set(results.jobs.seed.loc[job_ids]) - seeds)
    if other:
        notes.append(f"reference runs lack seed(s) {', '.join(map(str, other))}: FT compares "
                     f"with the reference seeds {', '.join(map(str, sorted(seeds)))}")
    return Transfer(per_run.reindex(job_ids).to_numpy(), "; ".join(notes) or None)


def _return_scale(results: Results, ref_curves: pd.DataFrame) -> tuple[pd.Series, pd.Series]:
    """Per task id: the random reference's return (0) and the reference runs' best (1)."""
    high = ref_curves.groupby(["task_id", "job_id"]).y.max().groupby(level="task_id").mean()
    low = results.random_returns()
    if low is None:
        low = ref_curves[ref_curves.t == 0].groupby("task_id").y.mean()
    return low, high
