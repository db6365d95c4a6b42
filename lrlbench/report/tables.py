"""Table 1: one row per method, P across runs with its spread and IQM, and the transfer metrics.

Rows are grouped by category in the registry's order (baseline, regularisation, gradient,
memory, expansion), as the paper's Table 1 groups methods, and sorted by P mean, best first,
within each group; the category is also a column, so CSV and JSON rows stand alone. Runs are
the complete jobs (every order and seed of the selection). P mean and std are over runs
(std n/a for one run); IQM pools the runs × tasks final returns p[K−1, j], its interval
resamples runs within each task (stratum = task id; see `lrlbench.metrics.iqm_with_ci`), with
the same seed for every method so a method's interval does not depend on which others are
shown. BWT, FWT, forgetting and success are means over runs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from rich import box
from rich.table import Table
from rich.text import Text

from lrlbench import metrics
from lrlbench.report.frames import Results

FORMATS = ("rich", "md", "csv", "latex", "json")  # the CLI's --format (rich: `rich_table`)
HEADERS = ("category", "method", "P mean", "P std", "IQM [95 % CI]", "BWT", "FWT", "forgetting",
           "success", "runs")


@dataclass(frozen=True)
class MethodTable:
    """The numbers (`frame`, one row per method, NaN where undefined), what they exclude
    (`note`), and whether the runs were computed by mixed code or setups (`provenance`)."""

    experiment: str
    k: int
    frame: pd.DataFrame
    note: str | None
    provenance: str | None = None

    @property
    def notes(self) -> list[str]:
        """What is printed under the table, one line each."""
        return [n for n in (self.note, self.provenance) if n]


def method_table(results: Results, methods: Sequence[str] | None = None,
                 order_id: str | None = None, *, reps: int = metrics.BOOTSTRAP_REPS,
                 seed: int = 0, strict: bool = False) -> MethodTable:
    """Table 1 over the complete jobs of `methods` and `order_id` (all if None); a ReportError
    if there are none, or (strict) if they were computed by mixed code or setups."""
    selected = results.select(methods, order_id)
    complete = selected.complete()
    provenance = complete.provenance_note(strict=strict)
    finals = complete.finals()
    order, jobs = complete.methods(), complete.jobs
    run = metrics.run_metrics(finals.p, finals.success, finals.initial)
    owner = jobs.method.to_numpy()
    rows = []
    for method in order:
        mine = owner == method
        performance = metrics.summarise(run.performance[mine])
        iqm, low, high = metrics.iqm_with_ci(_by_task(finals.p[mine, -1], finals.task_ids[mine]),
                                             reps=reps, seed=seed)
        rows.append({"category": jobs.category[mine].iloc[0], "method": method,
                     "P_mean": performance.mean, "P_std": performance.std, "IQM": iqm,
                     "IQM_low": low, "IQM_high": high, "BWT": run.bwt[mine].mean(),
                     "FWT": run.fwt[mine].mean(), "forgetting": run.forgetting[mine].mean(),
                     "success": run.success[mine].mean(), "runs": performance.n})
    rank = {c: n for n, c in enumerate(results.categories)}
    frame = pd.DataFrame(rows)
    frame = (frame.assign(rank=frame.category.map(rank))
             .sort_values(["rank", "P_mean"], ascending=[True, False], kind="stable")
             .drop(columns="rank").reset_index(drop=True))
    return MethodTable(results.experiment, finals.p.shape[-1], frame,
                       selected.exclusion_note(partial=False), provenance)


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


def _cells(row: pd.Series) -> list[str]:
    """One row as displayed: two decimals, success in percent, 'n/a' where undefined."""
    ci = ("n/a" if math.isnan(row.IQM_low) else f"{row.IQM_low:.2f}, {row.IQM_high:.2f}")
    success = "n/a" if math.isnan(row.success) else f"{100 * row.success:.1f}%"
    return [row.category, row.method, _num(row.P_mean), _num(row.P_std),
            f"{_num(row.IQM)} [{ci}]", _num(row.BWT), _num(row.FWT), _num(row.forgetting),
            success, str(row.runs)]


def _title(table: MethodTable) -> str:
    return (f"experiment {table.experiment}: P = mean_j p[K−1, j] over runs "
            f"(K = {table.k}), grouped by category, best P first")


def rich_table(table: MethodTable) -> Table:
    """For the terminal: the category as a heading row over its methods (a column fewer, so
    the table fits 100 columns), the exclusions as the caption."""
    out = Table(title=_title(table), caption="\n".join(table.notes) or None,
                box=box.SIMPLE_HEAD)
    out.add_column(HEADERS[1])
    for header in HEADERS[2:]:
        out.add_column(header, justify="right")
    previous = None
    for _, row in table.frame.iterrows():
        if row.category != previous:
            if previous is not None:
                out.add_section()
            out.add_row(Text(row.category, style="bold"))
        out.add_row(*(Text(c) for c in _cells(row)[1:]))
        previous = row.category
    return out


def render(table: MethodTable, fmt: str) -> str:
    """The table as md, csv, latex or json text (rich is `rich_table`)."""
    if fmt == "csv":
        return table.frame.to_csv(index=False)
    if fmt == "json":
        rows = [{k: (None if isinstance(v, float) and math.isnan(v) else v)
                 for k, v in record.items()} for record in table.frame.to_dict("records")]
        return json.dumps({"experiment": table.experiment, "k": table.k, "rows": rows,
                           "note": table.note, "provenance": table.provenance}, indent=2,
                          allow_nan=False) + "\n"
    if fmt == "md":
        lines = [f"**{_title(table)}**", "", "| " + " | ".join(HEADERS) + " |",
                 "|" + "|".join(["---"] * 2 + ["---:"] * (len(HEADERS) - 2)) + "|"]
        lines += ["| " + " | ".join(_cells(row)) + " |" for _, row in table.frame.iterrows()]
        return "\n".join(lines + [f"\n_{n}_" for n in table.notes]) + "\n"
    if fmt == "latex":
        return _latex(table)
    raise ValueError(f"unknown format {fmt!r}; valid: {', '.join(FORMATS[1:])}")


def _latex(table: MethodTable) -> str:
    """A booktabs tabular (needs \\usepackage{booktabs}), a midrule between categories."""
    lines = [f"% {_title(table)}", r"\begin{tabular}{ll" + "r" * (len(HEADERS) - 2) + "}",
             r"\toprule", " & ".join(_tex(h) for h in HEADERS) + r" \\", r"\midrule"]
    previous = None
    for _, row in table.frame.iterrows():
        if previous is not None and row.category != previous:
            lines.append(r"\midrule")
        lines.append(" & ".join(_tex(c) for c in _cells(row)) + r" \\")
        previous = row.category
    lines += [r"\bottomrule", r"\end{tabular}"]
    lines += [r"\par\footnotesize " + _tex(n) for n in table.notes]
    return "\n".join(lines) + "\n"


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
        "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
        "−": "-"}


def _tex(text: str) -> str:
    return "".join(_TEX.get(c, c) for c in text)
