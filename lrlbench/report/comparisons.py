"""rliable's comparisons of methods (Agarwal et al., 2021): optimality gap and probability of
improvement with their stratified-bootstrap CIs (`comparisons_table`), and performance
profiles with CI bands (`figure_profiles`).

All three work on one (runs, tasks) score matrix per method: a complete run's final return on
each task (the last row of p; the multitask upper bound's only row), columns by task id so
that a task is one stratum whatever its position in an order, divided by `threshold` (the
paper's 900, the return that counts as learned; `--threshold`): a score of 1 is a learned task,
and γ = 1 makes the optimality gap the mean shortfall from learning. The statistics are the
pure functions of `lrlbench.metrics`; every interval uses the same seed, so a method's numbers
do not depend on which others are shown.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from lrlbench import metrics
from lrlbench.report.figures import add_note, colours
from lrlbench.report.frames import THRESHOLD, ReportError, Results
from lrlbench.report.render import number

HEADERS = ("statistic", "X", "Y", "estimate [95 % CI]", "runs X", "runs Y")
PRIORITIES = (0, 0, 0, 1, 2, 2)  # when the terminal is narrow (0: never dropped)
GAP, IMPROVEMENT = "optimality gap", "P(X > Y)"
TAUS = 101  # points of a performance profile
CHUNK = 20_000_000  # bootstrap profile booleans held at once (≈ 20 MB)


@dataclass(frozen=True)
class Scores:
    """Per method (registry order) its (runs, tasks) score matrix over `tasks`, and the
    caveats of the selection (excluded jobs, mixed code or setups)."""

    by_method: dict[str, np.ndarray]
    tasks: list[str]
    notes: list[str]


@dataclass(frozen=True)
class Comparisons:
    """The comparison table: displayed `cells` (one gap section, one pair section), the numbers
    (`frame`: statistic, x, y, estimate, low, high, runs_x, runs_y) and the notes under it."""

    title: str
    sections: list[list[list[str]]]
    frame: pd.DataFrame
    notes: list[str]

    @property
    def cells(self) -> list[list[str]]:
        return [row for section in self.sections for row in section]


def score_matrices(results: Results, methods: Sequence[str] | None, order_id: str | None,
                   threshold: float, *, strict: bool = False) -> Scores:
    """Final return / threshold per complete run and task id; a ReportError when there is no
    complete run, or a method's runs do not all cover the same tasks (no common strata)."""
    if not threshold > 0:
        raise ReportError(f"--threshold must be > 0 to normalise returns, got {threshold:g}")
    selected = results.select(methods, order_id)
    complete = selected.complete()
    notes = [n for n in (selected.exclusion_note(partial=False),
                         complete.provenance_note(strict=strict)) if n]
    finals = complete.finals()
    last, _ = complete.final_rows(finals)
    tasks = sorted(set(finals.task_ids.ravel()))
    column = {t: n for n, t in enumerate(tasks)}
    scores = np.full((len(last), len(tasks)), np.nan)
    for r, ids in enumerate(finals.task_ids):
        scores[r, [column[t] for t in ids]] = last[r] / threshold
    owner = complete.jobs.method.to_numpy()
    by_method = {m: scores[owner == m] for m in complete.methods()}
    if gaps := [m for m, s in by_method.items() if np.isnan(s).any()]:
        raise ReportError(f"runs of {', '.join(gaps)} do not all cover the tasks "
                          f"{', '.join(tasks)}; compare one order at a time (--order)")
    return Scores(by_method, tasks, notes)


def comparisons_table(results: Results, methods: Sequence[str] | None = None,
                      order_id: str | None = None, *, threshold: float = THRESHOLD,
                      reps: int = metrics.BOOTSTRAP_REPS, seed: int = 0,
                      strict: bool = False) -> Comparisons:
    """Optimality gap per method and P(X > Y) per pair (X before Y in registry order), each
    with its stratified-bootstrap 95 % CI; a ReportError for fewer than two methods."""
    scores = score_matrices(results, methods, order_id, threshold, strict=strict)
    names = list(scores.by_method)
    if len(names) < 2:
        raise ReportError(f"comparisons need complete runs of at least two methods; "
                          f"experiment {results.experiment!r} has {', '.join(names)} only "
                          f"in this selection")
    rows = []
    for m in names:
        s = scores.by_method[m]
        rows.append((GAP, m, "", *metrics.bootstrap_ci(metrics.optimality_gap, s, reps=reps,
                                                       seed=seed), len(s), np.nan))
    for a, b in combinations(names, 2):
        x, y = scores.by_method[a], scores.by_method[b]
        rows.append((IMPROVEMENT, a, b, *metrics.bootstrap_ci(
            metrics.probability_of_improvement, x, y, reps=reps, seed=seed), len(x), len(y)))
    frame = pd.DataFrame(rows, columns=["statistic", "x", "y", "estimate", "low", "high",
                                        "runs_x", "runs_y"])
    frame[["estimate", "low", "high"]] = frame[["estimate", "low", "high"]].astype(float)
    cells = [[r.statistic, r.x, r.y, f"{number(r.estimate)} [{_interval(r.low, r.high)}]",
              str(r.runs_x), "" if np.isnan(r.runs_y) else str(int(r.runs_y))]
             for r in frame.itertuples()]
    gaps = len(names)
    notes = [f"score = final return / {threshold:g} per run and task (--threshold: 1 is a "
             f"learned task); optimality gap = mean over runs and tasks of max(1 − score, 0) "
             f"(γ = 1), lower is better",
             "P(X > Y) = mean over tasks of the chance that a run of X scores above a run of "
             "Y (ties ½); P(Y > X) = 1 − P(X > Y)",
             f"95 % CI: stratified bootstrap ({reps} replicates, runs resampled within each "
             f"of the {len(scores.tasks)} tasks, seed {seed}); n/a with one run each",
             *scores.notes]
    return Comparisons(f"experiment {results.experiment}: rliable's comparisons of final "
                       f"returns", [cells[:gaps], cells[gaps:]], frame, notes)


def _interval(low: float, high: float) -> str:
    return "n/a" if np.isnan(low) else f"{number(low)}, {number(high)}"


def profile_with_ci(scores: np.ndarray, taus: np.ndarray, *, reps: int = metrics.BOOTSTRAP_REPS,
                    seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`metrics.performance_profile` at `taus` with its bootstrap band, τ in chunks that
    keep memory bounded; each chunk redraws the same resamples (same seed), so the result
    equals one `bootstrap_ci` call over all τ."""
    size = max(1, CHUNK // (reps * scores.size))
    parts = [metrics.bootstrap_ci(lambda s, t=taus[i:i + size]: metrics.performance_profile(
        s, t), scores, reps=reps, seed=seed) for i in range(0, len(taus), size)]
    point, low, high = (np.concatenate(p) for p in zip(*parts, strict=True))
    return point, low, high


def figure_profiles(results: Results, methods: Sequence[str] | None = None,
                    order_id: str | None = None, *, strict: bool = False,
                    threshold: float = THRESHOLD) -> Figure:
    """Performance profiles: per method, the fraction of (run, task) scores above τ, with a
    95 % stratified-bootstrap band; τ = 1 (a learned task) dotted."""
    scores = score_matrices(results, methods, order_id, threshold, strict=strict)
    every = np.concatenate([s.ravel() for s in scores.by_method.values()])
    taus = np.linspace(min(0.0, every.min()), max(1.0, every.max()), TAUS)
    palette = colours(results)
    fig = Figure(figsize=(6.5, 4.2), layout="constrained")
    ax = fig.subplots()
    for method, s in scores.by_method.items():
        point, low, high = profile_with_ci(s, taus)
        ax.plot(taus, point, color=palette.get(method), label=f"{method} (n = {len(s)})")
        if np.isfinite(low).all():
            ax.fill_between(taus, low, high, color=palette.get(method), alpha=0.2, linewidth=0)
    ax.axvline(1.0, color="0.6", linestyle=":", linewidth=0.8)
    ax.set_xlabel(f"τ (final return / {threshold:g})")
    ax.set_ylabel("fraction of (run, task) scores > τ")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=8)
    ax.set_title(f"{results.experiment}: performance profiles over {len(scores.tasks)} tasks")
    add_note(fig, "bands: 95 % stratified-bootstrap CIs (runs resampled within each task)",
             *scores.notes)
    return fig
