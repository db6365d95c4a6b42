"""The smallest protocol in which the paper's effects can be seen, read off the reference runs.

From an experiment's single-task reference runs (one job per task and seed, evaluated every
`eval_every` steps):

* per task, the **budget**: the first evaluation step at which every seed's return is at or
  above the threshold, there and at the next evaluation (one lucky evaluation is not learning;
  the next one guards against it). The first B steps of a reference run are a run of budget B
  (nothing in single-task SAC depends on the budget), so its evaluation at B is what a B-step
  job would end with;
* the **tasks**: the `n_tasks` with the smallest budgets (every task of the suite is a
  different valve shape), and the protocol's `steps_per_task`, the largest of their budgets;
* the **final evaluation episodes**: enough that one p[i, j]'s standard error, the
  within-evaluation std over √n, is at most `se_fraction` of the task's return range (from the
  random reference: the `random` runs' final return, or without them the reference runs'
  initial evaluation, to the reference runs' best, as Continual World's FT normalises). The
  std is the 90th percentile of the chosen tasks' within-evaluation stds, so nine p's in ten
  meet the rule;
* the **cost** of one job at that protocol, from the reference runs' measured steps/s;
* the same episode rule over **every** task, for a protocol of all of them (the `paper`
  preset).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from lrlbench.report.frames import THRESHOLD, ReportError, Results
from lrlbench.report.learning import reference_curves

SE_FRACTION = 0.05
STD_QUANTILE = 0.9


@dataclass(frozen=True)
class Calibration:
    """Per task (frame) and the protocol chosen from it."""

    experiment: str
    threshold: float
    frame: pd.DataFrame
    """task, seeds, budget (NaN: not learned on every seed), low, best, within_std."""
    tasks: list[str]
    steps_per_task: int
    within_std: float
    span: float
    low_basis: str
    n_final_episodes: int
    job_minutes: float | None
    se_fraction: float
    n_final_every_task: int
    """The same rule over every task of the reference runs (for a protocol of all of them,
    such as the `paper` preset)."""

    @property
    def title(self) -> str:
        return (f"experiment {self.experiment}: reference runs; budget = first evaluation with "
                f"every seed ≥ {self.threshold:g} there and at the next one")

    def cells(self) -> list[list[str]]:
        """Per task: seeds, budget, random reference, best, within-evaluation std (p90)."""
        return [[r.task, str(r.seeds),
                 "not every seed" if np.isnan(r.budget) else f"{r.budget / 1e3:.0f}k",
                 f"{r.low:.0f}", f"{r.best:.0f}", f"{r.within_std:.0f}"]
                for r in self.frame.itertuples()]

    def notes(self) -> list[str]:
        """The protocol chosen, and why its numbers are what they are."""
        cost = ("n/a (no measured speed)" if self.job_minutes is None
                else f"≈ {self.job_minutes:.0f} min of one worker at the reference runs' speed")
        se = self.within_std / math.sqrt(self.n_final_episodes)
        return [f"protocol: tasks {', '.join(self.tasks)}, steps_per_task "
                f"{self.steps_per_task}, n_final_episodes {self.n_final_episodes}",
                f"a p's standard error: std {self.within_std:.0f} / √{self.n_final_episodes} "
                f"= {se:.0f} ≤ {self.se_fraction:.0%} of the smallest return range "
                f"{self.span:.0f} (random reference: {self.low_basis})",
                f"one job: {len(self.tasks)} × {self.steps_per_task} steps, {cost}",
                f"the same rule over every task ({len(self.frame)}, e.g. the paper preset): "
                f"n_final_episodes {self.n_final_every_task}"]


HEADERS = ("task", "seeds", "budget", "random", "best", "std p90")


def calibrate(results: Results, *, n_tasks: int = 3, threshold: float = THRESHOLD,
              min_seeds: int = 3, se_fraction: float = SE_FRACTION) -> Calibration:
    """A ReportError when fewer than `n_tasks` tasks are learned on `min_seeds` seeds. The
    random reference of a task no random run has (random runs cover their order's tasks, the
    reference runs every task) is the reference runs' initial evaluation of it."""
    if n_tasks < 1:
        raise ReportError(f"--calibrate-tasks must be ≥ 1, got {n_tasks}")
    refs, ev = reference_curves(results)
    initial = ev[ev.kind == "initial"].groupby("task").mean_return.mean()
    random = results.random_returns()
    if random is None:
        low = initial
        basis = "the reference runs' initial evaluation (no random runs in the experiment)"
    else:
        low = random.combine_first(initial)
        uncovered = [t for t in initial.index if t not in random.index]
        basis = "the random runs' final return" + (
            f"; the reference runs' initial evaluation on {', '.join(uncovered)}, which no "
            f"random run has" if uncovered else "")
    rows = []
    for task, group in ev.groupby("task", sort=False):
        curves = group.pivot_table(index="job_id", columns="x", values="mean_return")
        rows.append({"task": task, "seeds": len(curves),
                     "budget": _budget(curves, threshold) if len(curves) >= min_seeds
                     else np.nan,
                     "low": low.get(task, np.nan), "best": curves.max(axis=1).mean(),
                     "within_std": group.std_return.quantile(STD_QUANTILE)})
    frame = pd.DataFrame(rows).sort_values(["budget", "task"], na_position="last")
    learned = frame[frame.budget.notna()]
    if len(learned) < n_tasks:
        raise ReportError(f"only {len(learned)} task(s) ({', '.join(learned.task) or 'none'}) "
                          f"reach {threshold:g} on every one of ≥ {min_seeds} seeds; "
                          f"{n_tasks} are needed (more reference runs: lrlbench resume)")
    chosen = learned.head(n_tasks)
    std = float(chosen.within_std.max())
    span = float((chosen.best - chosen.low).min())
    n_final = _episodes(std, span, se_fraction)
    n_every = _episodes(float(frame.within_std.max()), float((frame.best - frame.low).min()),
                        se_fraction)
    steps = int(chosen.budget.max())
    speed = refs.jobs.steps_per_s[refs.jobs.order.str[0].isin(chosen.task)].mean()
    minutes = None if np.isnan(speed) else n_tasks * steps / speed / 60
    return Calibration(results.experiment, threshold, frame.reset_index(drop=True),
                       list(chosen.task), steps, std, span, basis, n_final, minutes,
                       se_fraction, n_every)


def _episodes(std: float, span: float, se_fraction: float) -> int:
    """The fewest episodes whose standard error std/√n is ≤ se_fraction × span."""
    return max(1, math.ceil((std / (se_fraction * span)) ** 2))


def _budget(curves: pd.DataFrame, threshold: float) -> float:
    """First step (column) where every seed (row) is ≥ threshold there and at the next step."""
    ok = (curves >= threshold).all(axis=0).to_numpy()
    steps = curves.columns.to_numpy()
    for n in range(len(steps) - 1):
        if ok[n] and ok[n + 1]:
            return float(steps[n])
    return np.nan
