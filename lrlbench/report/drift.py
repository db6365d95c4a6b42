"""Policy drift against forgetting: does a forgotten task's policy move, and does a policy that
moves lose its task? One point per (run, past task): the task's forgetting F_j and how far its
deterministic action tanh μ_j(s) moved from the end of task j to the end of the sequence
(`lrlbench.runner.drift`). The action distance, not the stored Gaussian KL: the KL is unbounded
where a policy's σ collapses to its floor (SAC and A-GEM reach 10⁴–10¹⁹ there), so it orders
near-deterministic policies by their σ rather than by how far their actions moved."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from lrlbench import metrics
from lrlbench.report.figures import add_note, colours
from lrlbench.report.frames import ReportError, Results


def figure_drift(results: Results, methods: Sequence[str] | None = None,
                 order_id: str | None = None, *, strict: bool = False) -> Figure:
    """Scatter of action drift against forgetting, a colour per method."""
    selected = results.select(methods, order_id).complete()
    provenance = selected.provenance_note(strict=strict)
    finals = selected.finals()
    # From the end of task j's own training, where the KL's reference policy is taken.
    forgot = metrics.forgetting(finals.p, "cw")  # (runs, K−1) by position
    points: dict[str, list[tuple[float, float]]] = {}
    for n, (method, drift) in enumerate(zip(selected.jobs.method, selected.jobs.drift,
                                            strict=True)):
        for j, _, distance in drift:
            if j < forgot.shape[1] and np.isfinite(forgot[n, j]):
                points.setdefault(method, []).append((forgot[n, j], distance))
    if not points:
        raise ReportError("no policy drift stored for these jobs (lifelong runs of schema 4 "
                          "or later store it when they finish)")
    palette = colours(results)
    fig = Figure(figsize=(6.5, 4.2), layout="constrained")
    ax = fig.subplots()
    for method, xy in points.items():
        x, y = np.array(xy).T
        ax.scatter(x, y, s=18, alpha=0.8, color=palette.get(method), label=method)
    ax.axvline(0, color="0.6", linewidth=0.8)
    ax.set_xlabel("forgetting F_j = p[j, j] − p[K−1, j]")
    ax.set_ylabel("action drift ‖tanh μ_j(s) − tanh μ_K(s)‖₂")
    ax.legend(fontsize=8)
    ax.set_title(f"{results.experiment}: policy drift against forgetting, per run and task")
    add_note(fig, selected.exclusion_note(partial=False), provenance)
    return fig
