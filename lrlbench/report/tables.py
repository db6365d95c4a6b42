"""Table 1: one row per method, P across runs with its spread and IQM, and the transfer metrics.

Rows are grouped by category in the registry's order (baseline, the multitask upper bound,
regularisation, gradient, memory, expansion), as the paper's Table 1 groups methods, and sorted
by P_final mean, best first, within each group; the category is also a column, so CSV and JSON
rows stand alone. Runs are the complete jobs (every order and seed of the selection). P_final
mean and std are over runs (std n/a for one run); P_best is each run's best evaluation point
(a post-hoc choice, `metrics.best_performance`), averaged over runs; IQM pools the runs × tasks
final returns, its interval resamples runs within each task (stratum = task id; see
`lrlbench.metrics.iqm_with_ci`), with the same seed for every method so a method's interval does
not depend on which others are shown. BWT, zero-shot FWT, Continual World's FT (only when the
experiment has reference runs), forgetting (Chaudhry et al.'s by default; Continual World's
with `forgetting_measure="cw"`, which adds nothing to BWT) and success are means over runs.
The multitask upper bound has a single-row p: P and success only.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from rich.table import Table

from lrlbench import metrics
from lrlbench.report.frames import MULTITASK, REFERENCE_RUN, Results
from lrlbench.report.render import Column, fitted, tex
from lrlbench.report.transfer import DEFAULT_BASIS, forward_transfer

FORMATS = ("rich", "md", "csv", "latex", "json")  # the CLI's --format (rich: `rich_table`)
# (frame key, header, priority when the terminal is narrow: 0 never dropped, highest first)
COLUMNS = (("category", "category", 0), ("method", "method", 0), ("P_final", "P final", 1),
           ("P_std", "P std", 2), ("P_best", "P best†", 2), ("IQM", "IQM [95 % CI]", 6),
           ("BWT", "BWT", 3), ("FWT_init", "FWT init", 5), ("FT", "FT (CW)", 3),
           ("forgetting", "forgetting", 3), ("drift_action", "drift ‖Δa‖", 5),
           ("success", "success", 3), ("memory_mib", "memory MiB", 6),
           ("wall_h", "wall h", 7), ("steps_per_s", "steps/s", 7), ("rss_gib", "RSS GiB", 7),
           ("runs", "runs", 4))
P_BEST_NOTE = ("† P best: each run's evaluation point with the highest mean return over the K "
               "tasks, chosen post hoc (as the paper's authors chose checkpoints); optimistic, "
               "not a held-out selection")
DRIFT_NOTE = ("drift ‖Δa‖: mean over past tasks j of ‖tanh μ_j(s) − tanh μ_K(s)‖₂ on task j's "
              "kept states, from the end of its training to the end of the sequence; bounded, "
              "where the Gaussian KL (drift_kl in csv/json) is unbounded once a policy's σ "
              "collapses")
FORGETTING_NOTES = {
    "max": "forgetting: max_{j≤l<K−1} p[l, j] − p[K−1, j], the drop from a task's best once "
           "trained, mean over the K−1 earlier tasks (Chaudhry et al. 2018)",
    "cw": "forgetting: p[j, j] − p[K−1, j], mean over all K tasks, the last counting 0 "
          "(Continual World)"}


@dataclass(frozen=True)
class MethodTable:
    """The numbers (`frame`, one row per method, NaN where undefined), what they exclude
    (`note`), whether the runs were computed by mixed code or setups (`provenance`), and the
    caveats every rendering repeats (`caveats`: P_best is post hoc, FT's reference)."""

    experiment: str
    k: int
    frame: pd.DataFrame
    note: str | None
    provenance: str | None = None
    caveats: tuple[str, ...] = ()
    has_ft: bool = False

    @property
    def notes(self) -> list[str]:
        """What is printed under the table, one line each."""
        return [n for n in (self.note, self.provenance, *self.caveats) if n]

    @property
    def columns(self) -> list[tuple[str, str, int]]:
        """The displayed columns: FT only when the experiment has reference runs; drift and
        cost only when some run recorded them (schema 4 and later)."""
        return [c for c in COLUMNS if (c[0] != "FT" or self.has_ft)
                and (c[0] not in COST_COLUMNS or self.frame[c[0]].notna().any())]


def method_table(results: Results, methods: Sequence[str] | None = None,
                 order_id: str | None = None, *, reps: int = metrics.BOOTSTRAP_REPS,
                 seed: int = 0, strict: bool = False, forgetting_measure: str = "max",
                 ft_basis: str = DEFAULT_BASIS) -> MethodTable:
    """Table 1 over the complete jobs of `methods` and `order_id` (all if None); a ReportError
    if there are none, or (strict) if they were computed by mixed code or setups."""
    selected = results.select(methods, order_id)
    complete = selected.complete()
    provenance = complete.provenance_note(strict=strict)
    finals = complete.finals()
    order, jobs = complete.methods(), complete.jobs
    run = metrics.run_metrics(finals.p, finals.initial, forgetting_measure=forgetting_measure)
    last, last_success = complete.final_rows(finals)
    best = metrics.best_performance(complete.evaluation_points(finals))
    owner = jobs.method.to_numpy()
    lifelong = owner != MULTITASK
    transfer = forward_transfer(results, finals.job_ids[lifelong], ft_basis)
    ft = np.full(len(owner), np.nan)
    ft[lifelong] = transfer.ft
    fwt = np.where(lifelong, run.fwt, np.nan)  # multitask's one row has no zero-shot entries
    rows = []
    for method in order:
        mine = owner == method
        performance = metrics.summarise(last[mine].mean(axis=-1))
        iqm, low, high = metrics.iqm_with_ci(_by_task(last[mine], finals.task_ids[mine]),
                                             reps=reps, seed=seed)
        rows.append({"category": jobs.category[mine].iloc[0], "method": method,
                     "P_final": performance.mean, "P_std": performance.std,
                     "P_best": best[mine].mean(), "IQM": iqm, "IQM_low": low,
                     "IQM_high": high, "BWT": run.bwt[mine].mean(),
                     "FWT_init": fwt[mine].mean(), "FT": ft[mine].mean(),
                     "forgetting": run.forgetting[mine].mean(),
                     "success": last_success[mine].mean(axis=-1).mean(),
                     **_mean_where_known(jobs[mine], COST_COLUMNS), "runs": performance.n})
    rank = {c: n for n, c in enumerate(results.categories)}
    frame = pd.DataFrame(rows)
    frame = (frame.assign(rank=frame.category.map(rank))
             .sort_values(["rank", "P_final"], ascending=[True, False], kind="stable")
             .drop(columns="rank").reset_index(drop=True))
    has_ft = REFERENCE_RUN in set(results.jobs.method)
    ft_note = (f"FT (CW): Continual World's forward transfer on {ft_basis}-normalised curves "
               f"against the reference runs" if has_ft else None)
    drift_note = DRIFT_NOTE if frame.drift_action.notna().any() else None
    caveats = tuple(n for n in (P_BEST_NOTE, ft_note, transfer.note,
                                FORGETTING_NOTES[forgetting_measure], drift_note) if n)
    return MethodTable(results.experiment, finals.p.shape[-1], frame,
                       selected.exclusion_note(partial=False), provenance, caveats, has_ft)


def forgetting_table(results: Results, methods: Sequence[str] | None = None,
                     order_id: str | None = None, measure: str = "max", *,
                     strict: bool = False) -> tuple[pd.DataFrame, list[str]]:
    """Per method (rows) and task id (columns): the `measure`'s F_j averaged over the complete
    runs, and the mean Table 1 shows; NaN where a task was always last (nothing after it to
    forget by) and for the multitask upper bound (one row, nothing forgotten by construction).
    With the notes Table 1 prints: the jobs left out, and mixed provenance (strict: refused)."""
    selected = results.select(methods, order_id)
    complete = selected.complete()
    notes = [n for n in (selected.exclusion_note(partial=False),
                         complete.provenance_note(strict=strict), FORGETTING_NOTES[measure]) if n]
    finals = complete.finals()
    forgot = metrics.forgetting(finals.p, measure)  # (runs, K−1), by position
    k = finals.p.shape[-1]
    padded = np.concatenate([forgot, np.full((len(forgot), 1), np.nan)], axis=1)
    frame = pd.DataFrame({"method": np.repeat(complete.jobs.method.to_numpy(), k),
                          "task": finals.task_ids.ravel(), "F": padded.ravel()})
    frame = frame[frame.method != MULTITASK]
    tasks = list(dict.fromkeys(t for o in complete.orders() for t in complete.order_tasks(o)))
    wide = frame.groupby(["method", "task"], sort=False).F.mean().unstack("task")
    kept = [m for m in complete.methods() if m in wide.index]
    mean = pd.Series(metrics.mean_forgetting(finals.p, measure),
                     index=complete.jobs.method.to_numpy()).groupby(level=0).mean()
    return wide.reindex(index=kept, columns=tasks).assign(mean=mean.reindex(kept)), notes


COST_COLUMNS = ("drift_action", "drift_kl", "memory_mib", "wall_h", "steps_per_s", "rss_gib")


def _mean_where_known(jobs: pd.DataFrame, keys: Sequence[str]) -> dict[str, float]:
    """Each column's mean over the runs that recorded it (NaN if none did: run before
    schema 4, or a method with no past task to drift)."""
    return {k: float(np.nanmean(v)) if np.isfinite(v := jobs[k].to_numpy(float)).any()
            else math.nan for k in keys}


def _by_task(last_rows: np.ndarray, task_ids: np.ndarray) -> np.ndarray:
    """(runs, K) returns by position → (runs, tasks) by task id, NaN where a run lacks a task."""
    tasks = sorted(set(task_ids.ravel()))
    column = {t: n for n, t in enumerate(tasks)}
    out = np.full((last_rows.shape[0], len(tasks)), np.nan)
    for r in range(last_rows.shape[0]):
        out[r, [column[t] for t in task_ids[r]]] = last_rows[r]
    return out


def _num(x: float) -> str:
    return "n/a" if math.isnan(x) else f"{x:.2f}"


def _cells(row: pd.Series, columns: Sequence[tuple[str, str, int]]) -> list[str]:
    """One row as displayed: two decimals, success in percent, 'n/a' where undefined."""
    out = []
    for key, _, _ in columns:
        if key == "IQM":
            ci = ("n/a" if math.isnan(row.IQM_low) else f"{row.IQM_low:.2f}, {row.IQM_high:.2f}")
            out.append(f"{_num(row.IQM)} [{ci}]")
        elif key == "success":
            out.append("n/a" if math.isnan(row.success) else f"{100 * row.success:.1f}%")
        elif key in ("category", "method", "runs"):
            out.append(str(row[key]))
        else:
            out.append(_num(row[key]))
    return out


def _title(table: MethodTable) -> str:
    return (f"experiment {table.experiment}: P = mean_j p[K−1, j] over runs "
            f"(K = {table.k}), grouped by category, best P first")


def rich_table(table: MethodTable, width: int = 200) -> Table:
    """For the terminal: the category as a heading row over its methods, the notes as the
    caption, low-priority columns left out (and named) where `width` columns are too few."""
    columns = [c for c in table.columns if c[0] != "category"]
    sections = [(str(category), [_cells(row, columns) for _, row in group.iterrows()])
                for category, group in table.frame.groupby("category", sort=False)]
    return fitted(_title(table), [Column(h, p, "left" if p == 0 else "right")
                                  for _, h, p in columns], sections, table.notes, width)


def render(table: MethodTable, fmt: str) -> str:
    """The table as md, csv, latex or json text (rich is `rich_table`)."""
    if fmt == "csv":
        return table.frame.to_csv(index=False)
    if fmt == "json":
        rows = [{k: (None if isinstance(v, float) and math.isnan(v) else v)
                 for k, v in record.items()} for record in table.frame.to_dict("records")]
        return json.dumps({"experiment": table.experiment, "k": table.k, "rows": rows,
                           "note": table.note, "provenance": table.provenance,
                           "caveats": list(table.caveats)}, indent=2, allow_nan=False) + "\n"
    if fmt == "md":
        headers = [h for _, h, _ in table.columns]
        lines = [f"**{_title(table)}**", "", "| " + " | ".join(headers) + " |",
                 "|" + "|".join(["---"] * 2 + ["---:"] * (len(headers) - 2)) + "|"]
        lines += ["| " + " | ".join(_cells(row, table.columns)) + " |"
                  for _, row in table.frame.iterrows()]
        return "\n".join(lines + [f"\n_{n}_" for n in table.notes]) + "\n"
    if fmt == "latex":
        return _latex(table)
    raise ValueError(f"unknown format {fmt!r}; valid: {', '.join(FORMATS[1:])}")


def _latex(table: MethodTable) -> str:
    """A booktabs tabular (needs \\usepackage{booktabs}), a midrule between categories."""
    headers = [h for _, h, _ in table.columns]
    lines = [f"% {_title(table)}", r"\begin{tabular}{ll" + "r" * (len(headers) - 2) + "}",
             r"\toprule", " & ".join(tex(h) for h in headers) + r" \\", r"\midrule"]
    previous = None
    for _, row in table.frame.iterrows():
        if previous is not None and row.category != previous:
            lines.append(r"\midrule")
        lines.append(" & ".join(tex(c) for c in _cells(row, table.columns)) + r" \\")
        previous = row.category
    lines += [r"\bottomrule", r"\end{tabular}"]
    lines += [r"\par\footnotesize " + tex(n) for n in table.notes]
    return "\n".join(lines) + "\n"
