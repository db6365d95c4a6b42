"""Is bf16 harmless to learning? Two stored experiments of reference runs, fp32 and bf16.

Reads (trains nothing) the single-task reference runs of both experiments and applies the
criterion fixed in docs/performance.md before the bf16 runs: per task, the Welch 95 % CI of
bf16 − fp32 for the final return and for the mean return over the curve contains 0; the
number of seeds reaching the threshold differs by at most one and the ranges of their first
steps overlap; no non-finite return. Prints a table per task, writes the curves (mean ± std
over seeds of each arm) to --figure, and the verdict last.

    python benchmarks/precision_parity.py \\
        --fp32 results/reference-paper.sqlite:reference-paper \\
        --bf16 results/precision-parity.sqlite:parity-bf16 --tasks T0,T1 \\
        --figure docs/learning/precision-parity.png
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
from matplotlib.figure import Figure

from lrlbench import metrics
from lrlbench.db.connection import database_url
from lrlbench.report.frames import load_results
from lrlbench.report.learning import reference_curves

THRESHOLD = 900.0


@dataclass(frozen=True)
class Arm:
    """One precision's reference runs of one task: per seed, the curve and its summaries."""

    steps: np.ndarray  # (seeds, points)
    returns: np.ndarray  # (seeds, points)
    final: np.ndarray  # (seeds,)

    @property
    def curve_mean(self) -> np.ndarray:
        return np.nanmean(self.returns, axis=1)

    @property
    def first(self) -> np.ndarray:
        return metrics.first_crossing(self.steps, self.returns, THRESHOLD)


def load_arm(spec: str, task: str) -> Arm:
    """``DB:EXPERIMENT``'s complete reference runs of ``task``."""
    path, _, experiment = spec.rpartition(":")
    refs, ev = reference_curves(load_results(database_url(path), experiment))
    ev = ev[ev.task == task]
    jobs = ev.job_id.unique()
    curves = [g for _, g in ev.groupby("job_id")]
    n = max(len(g) for g in curves)
    steps, returns = np.full((len(curves), n), np.nan), np.full((len(curves), n), np.nan)
    for row, g in enumerate(curves):
        steps[row, : len(g)], returns[row, : len(g)] = g.x, g.mean_return
    return Arm(steps, returns, refs.ends.take(jobs).p[:, 0, 0])


def first_range(arm: Arm, budget: float) -> tuple[float, float]:
    """The first steps' range over seeds; a seed that never reaches counts as after budget."""
    first = np.where(np.isnan(arm.first), budget + 1, arm.first)
    return float(first.min()), float(first.max())


def verdict(fp32: Arm, bf16: Arm, budget: float) -> tuple[list[str], bool]:
    """The criterion's four checks on one task: lines to print, and whether all hold."""
    lines, ok = [], True
    for name, a, b in (("final return", fp32.final, bf16.final),
                       ("curve mean", fp32.curve_mean, bf16.curve_mean)):
        diff, lo, hi = metrics.welch_interval((b, a), (1.0, -1.0))
        holds = lo <= 0.0 <= hi
        ok &= holds
        lines.append(f"  {name:13} fp32 {a.mean():7.1f} ± {a.std(ddof=1):6.1f}  bf16 "
                     f"{b.mean():7.1f} ± {b.std(ddof=1):6.1f}  bf16−fp32 {diff:+7.1f} "
                     f"[{lo:+7.1f}, {hi:+7.1f}] (width {hi - lo:.0f})  "
                     f"{'holds' if holds else 'FAILS'}")
    reached = (int((~np.isnan(fp32.first)).sum()), int((~np.isnan(bf16.first)).sum()))
    (a_lo, a_hi), (b_lo, b_hi) = first_range(fp32, budget), first_range(bf16, budget)
    overlap = a_lo <= b_hi and b_lo <= a_hi
    holds = abs(reached[0] - reached[1]) <= 1 and overlap
    ok &= holds

    def k(step: float) -> str:
        return f"{step / 1e3:.0f}k" if step <= budget else "never"

    lines.append(f"  reached {THRESHOLD:g}   fp32 {reached[0]}/{len(fp32.final)} "
                 f"(first {k(a_lo)}–{k(a_hi)})  bf16 {reached[1]}/{len(bf16.final)} "
                 f"(first {k(b_lo)}–{k(b_hi)})  {'holds' if holds else 'FAILS'}")
    finite = bool(np.isfinite(bf16.final).all() and np.isfinite(bf16.returns[
        ~np.isnan(bf16.returns)]).all())
    ok &= finite
    lines.append(f"  finite        {'holds' if finite else 'FAILS'}")
    return lines, ok


def figure(arms: dict[str, dict[str, Arm]]) -> Figure:
    fig = Figure(figsize=(4.2 * len(arms), 3.0), layout="constrained")
    for ax, (task, pair) in zip(fig.subplots(1, len(arms), squeeze=False)[0], arms.items(),
                                strict=True):
        for colour, (name, arm) in zip(("C0", "C3"), pair.items(), strict=True):
            x, m, s = arm.steps[0], np.nanmean(arm.returns, 0), np.nanstd(arm.returns, 0, ddof=1)
            ax.plot(x, m, color=colour, label=f"{name} ({len(arm.final)} seeds)")
            ax.fill_between(x, m - s, m + s, color=colour, alpha=0.2, linewidth=0)
        ax.axhline(THRESHOLD, color="0.4", linestyle="--", linewidth=0.8)
        ax.set_title(f"task {task}: mean ± std over seeds", fontsize=9)
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
        ax.legend(fontsize=8)
    return fig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--fp32", required=True, help="DB:EXPERIMENT of the fp32 arm")
    parser.add_argument("--bf16", required=True, help="DB:EXPERIMENT of the bf16 arm")
    parser.add_argument("--tasks", default="T0,T1")
    parser.add_argument("--budget", type=float, default=80_000)
    parser.add_argument("--figure", default=None, help="write the curves here (PNG)")
    args = parser.parse_args()
    arms = {task: {"fp32": load_arm(args.fp32, task), "bf16": load_arm(args.bf16, task)}
            for task in args.tasks.split(",")}
    every = True
    for task, pair in arms.items():
        lines, ok = verdict(pair["fp32"], pair["bf16"], args.budget)
        every &= ok
        print(f"{task}: {'harmless' if ok else 'NOT shown harmless'}")
        print("\n".join(lines))
    if args.figure:
        figure(arms).savefig(args.figure, dpi=120)
        print(f"wrote {args.figure}")
    print(f"bf16 parity on {args.tasks}: {'holds' if every else 'does not hold'}")


if __name__ == "__main__":
    main()
