"""Does SAC learn each task at this budget? The reference runs (single-task SAC from scratch,
one job per task and seed) per task: the first step at which the evaluation return reaches the
threshold (900, the paper's), the best and the final return, the final success, over seeds.

A run's curve is its initial (step 0), periodic and final (at steps_per_task) evaluations, as
every report places them (`frames`). First step: mean and std over the seeds that reach the
threshold, with how many did ("reached"); a seed that never does has no first step, so
averaging it in would need an invented number. Other columns: mean and std over seeds (std
n/a for one seed). `figure_learning` draws each task's mean curve with a ± std band.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

from lrlbench import metrics
from lrlbench.report.figures import add_note, format_steps, grid
from lrlbench.report.frames import THRESHOLD, ReportError, Results
from lrlbench.report.render import number


@dataclass(frozen=True)
class LearningTable:
    """One row per task (frame), the threshold and what was left out (note)."""

    experiment: str
    threshold: float
    frame: pd.DataFrame
    note: str | None

    @property
    def title(self) -> str:
        return (f"experiment {self.experiment}: reference runs (single-task SAC), per task; "
                f"first step with return ≥ {self.threshold:g}")

    def cells(self) -> list[list[str]]:
        """The displayed rows: mean ± std, steps in thousands."""
        out = []
        for row in self.frame.itertuples():
            first = ("never" if row.reached == 0 else
                     f"{row.first_step_mean / 1e3:.1f}k ± {_k(row.first_step_std)}")
            out.append([row.task, first, f"{row.reached}/{row.seeds}",
                        f"{number(row.best_mean, 1)} ± {number(row.best_std, 1)}",
                        f"{number(row.final_mean, 1)} ± {number(row.final_std, 1)}",
                        f"{100 * row.success_mean:.0f}% ± {number(100 * row.success_std, 0)}",
                        str(row.seeds)])
        return out


HEADERS = ("task", "first step", "reached", "best return", "final return", "final success",
           "seeds")


def _k(steps: float) -> str:
    return "n/a" if np.isnan(steps) else f"{steps / 1e3:.1f}k"


def reference_curves(results: Results) -> tuple[Results, pd.DataFrame]:
    """The complete reference runs, and their evaluations (`Results.evaluations`) by job and
    step with each run's task id; a ReportError when none is complete."""
    refs = results.reference_runs()
    done = refs.complete_ids()
    if done.size == 0:
        raise ReportError(f"no reference run in experiment {results.experiment!r} is complete "
                          f"yet ({refs.exclusion_note(partial=False)})")
    refs = refs.only(done)
    ev = refs.evaluations.sort_values(["job_id", "x"], kind="stable")
    return refs, ev.assign(task=ev.job_id.map(refs.jobs.order.str[0]))


def learning_table(results: Results, threshold: float = THRESHOLD) -> LearningTable:
    """Per task of the reference runs; a ReportError when the experiment has none complete."""
    refs, ev = reference_curves(results)
    point = ev.groupby("job_id").cumcount().to_numpy()
    jobs = ev.job_id.unique()
    row = np.searchsorted(jobs, ev.job_id.to_numpy())
    steps = np.full((len(jobs), point.max() + 1), np.nan)
    values = steps.copy()
    steps[row, point], values[row, point] = ev.x.to_numpy(), ev.mean_return.to_numpy()
    finals = refs.ends.take(jobs)
    per_run = pd.DataFrame({"task": refs.jobs.order.loc[jobs].str[0].to_numpy(),
                            "first": metrics.first_crossing(steps, values, threshold),
                            "best": np.nanmax(values, axis=1), "final": finals.p[:, 0, 0],
                            "success": finals.success[:, 0, 0]})
    stats = per_run.groupby("task", sort=False).agg(
        seeds=("final", "size"), reached=("first", "count"), first_step_mean=("first", "mean"),
        first_step_std=("first", "std"), best_mean=("best", "mean"), best_std=("best", "std"),
        final_mean=("final", "mean"), final_std=("final", "std"),
        success_mean=("success", "mean"), success_std=("success", "std"))
    order = sorted(stats.index, key=_task_key)
    frame = stats.reindex(order).reset_index()
    return LearningTable(results.experiment, threshold, frame,
                         results.reference_runs().exclusion_note(partial=False))


def _task_key(task: str) -> tuple[int, str]:
    """T2 before T10: by the number in the id, then the id."""
    digits = "".join(c for c in task if c.isdigit())
    return (int(digits) if digits else 0, task)


def figure_learning(results: Results, threshold: float = THRESHOLD) -> Figure:
    """A panel per task: the reference runs' mean return along training, ± std over seeds,
    the threshold dashed."""
    _, ev = reference_curves(results)
    curves = ev.groupby(["task", "x"]).mean_return.agg(["mean", "std", "count"])
    tasks = sorted(ev.task.unique(), key=_task_key)
    fig, axes = grid(len(tasks), 5, (3.0, 2.4), sharex=True, sharey=True)
    for ax, task in zip(axes, tasks, strict=True):
        c = curves.loc[task]
        ax.plot(c.index, c["mean"], color="C0", linewidth=1.2)
        ax.fill_between(c.index, c["mean"] - c["std"].fillna(0), c["mean"] + c["std"].fillna(0),
                        color="C0", alpha=0.2, linewidth=0)
        ax.axhline(threshold, color="0.4", linestyle="--", linewidth=0.8)
        ax.set_title(f"task {task} ({int(c['count'].max())} seed(s))", fontsize=9)
        ax.xaxis.set_major_formatter(FuncFormatter(format_steps))
    for ax in axes[-min(len(tasks), 5):]:
        ax.set_xlabel("environment steps", fontsize=8)
    for ax in axes[::5]:
        ax.set_ylabel("return", fontsize=8)
    fig.suptitle(f"{results.experiment}: reference runs (single-task SAC); band ± std over "
                 f"seeds, dashed: return {threshold:g}", fontsize=10)
    add_note(fig, results.reference_runs().exclusion_note(partial=False))
    return fig
