"""Policy drift against forgetting: does a forgotten task's policy move, and does a policy that
moves lose its task? One point per (run, past task): the task's forgetting F_j and the KL of
its policy from the end of task j to the end of the sequence (`lrlbench.runner.drift`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from lrlbench import metrics
from lrlbench.report.figures import add_note, colours
from lrlbench.report.frames import ReportError, Results


def figure_drift(results: Results, methods: Sequence[str] | None = None,
                 order_id: str | None = None, *, strict: bool = False) -> Figure:
    """Scatter of KL drift (symlog) against forgetting, a colour per method."""
    selected = results.select(methods, order_id).complete()
    provenance = selected.provenance_note(strict=strict)
    finals = selected.finals()
    # From the end of task j's own training, where the KL's reference policy is taken.
    forgot = metrics.forgetting(finals.p, "cw")  # (runs, K−1) by position
    points: dict[str, list[tuple[float, float]]] = {}
    for n, (method, drift) in enumerate(zip(selected.jobs.method, selected.jobs.drift,
                                            strict=True)):
        for j, kl, _ in drift:
            if j < forgot.shape[1] and np.isfinite(forgot[n, j]):
                points.setdefault(method, []).append((forgot[n, j], kl))
    if not points:
        raise ReportError("no policy drift stored for these jobs (lifelong runs of schema 4 "
                          "or later store it when they finish)")
    palette = colours(results)
    fig = Figure(figsize=(6.5, 4.2), layout="constrained")
    ax = fig.subplots()
    for method, xy in points.items():
        x, y = np.array(xy).T
        ax.scatter(x, y, s=18, alpha=0.8, color=palette.get(method), label=method)
    ax.set_yscale("symlog", linthresh=1e-3)
    ax.axvline(0, color="0.6", linewidth=0.8)
    ax.set_xlabel("forgetting F_j = p[j, j] − p[K−1, j]")
    ax.set_ylabel("KL(π_j at the end of task j ‖ π_j at the end)")
    ax.legend(fontsize=8)
    ax.set_title(f"{results.experiment}: policy drift against forgetting, per run and task")
    add_note(fig, selected.exclusion_note(partial=False), provenance)
    return fig
