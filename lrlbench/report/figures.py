"""The paper's figures from the results database, as matplotlib Figures (not pyplot).

Each function takes the whole experiment's `Results` and a method selection, so a method keeps
its colour whatever `--algo` shows (oracle black, random grey, the others tab10 without its
grey, in category order) and Fig. 2 finds its Oracle and Random references even when they
are not selected. Figures are built on `matplotlib.figure.Figure` directly: no GUI backend and
no global pyplot state; `save_figure` renders through Agg (PNG) or the vector backends (SVG,
PDF). Caveats (excluded or unfinished jobs, the order shown, jobs computed by mixed code or
setups) are written under each figure.

- Fig. 2 (`figure_final_per_task`): a panel per method, bars of p[K−1, j] per task id (mean
  over complete runs, error bar = std), Oracle and Random drawn over them as references.
- Fig. 3 (`figure_curves`): a panel per task of one order, each method's return on that task
  along the training axis (mean over runs, band ± std; a method with unfinished runs dashed
  and labelled so, its curve as far as they got), the task's own training span shaded and
  every task boundary dotted.
- Fig. 4 (`figure_orders`): P per method, one bar series per task order.
- learning (`learning.figure_learning`): the reference runs' curves per task, ± std band.

The multitask upper bound (trained on all tasks at once) appears in Figs. 2 and 4; Fig. 3 and
the matrix leave it out, as it has no task-by-task training axis.

- profiles (`comparisons.figure_profiles`): rliable's performance profiles, ± 95 % CI band.
- matrix (`figure_matrix`): a heatmap of the mean p[i, j] per method for one order, values
  printed in the cells while there are at most 400 cells in all (up to four methods at
  K = 10); cells not evaluated yet are grey.
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib import colormaps
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import FuncFormatter

from lrlbench.report.frames import MULTITASK, REFERENCES, THRESHOLD, ReportError, Results

FIGURES = ("2", "3", "4", "matrix", "learning", "drift", "profiles")  # the CLI's --fig
SUFFIXES = (".png", ".svg", ".pdf")
NOTE_GID = "lrlbench-note"
BULLET = "• "
ANNOTATED_CELLS = 400  # the matrix prints values up to this many cells in all (text is slow)
LEGEND_WIDTH = 2.6  # inches beside the panels for a figure legend
PALETTE = tuple(f"C{n}" for n in (0, 1, 2, 3, 4, 5, 6, 8, 9))  # tab10 less its grey (random's)
REFERENCE_STYLE = {"oracle": ("black", "^"), "random": ("0.55", "v")}


def colours(results: Results) -> dict[str, str]:
    """A fixed colour per method of the experiment."""
    others = [m for m in results.methods() if m not in REFERENCES]
    out = {m: PALETTE[n % len(PALETTE)] for n, m in enumerate(others)}
    return out | {m: colour for m, (colour, _) in REFERENCE_STYLE.items()}


def check_path(path: Path) -> Path:
    """A figure file matplotlib can write: a known suffix in an existing directory."""
    if path.suffix.lower() not in SUFFIXES:
        raise ReportError(f"cannot write {path}: choose a .png, .svg or .pdf file")
    if not path.absolute().parent.is_dir():
        raise ReportError(f"cannot write {path}: {path.absolute().parent} is not a directory")
    return path


def save_figure(fig: Figure, path: Path) -> Path:
    """Write at 150 dpi; PNGs at zlib level 1 (a tenth larger, a quarter faster to write)."""
    png = check_path(path).suffix.lower() == ".png"
    fig.savefig(path, dpi=150, **({"pil_kwargs": {"compress_level": 1}} if png else {}))
    return path


def grid(n: int, max_cols: int, panel: tuple[float, float], *, extra_width: float = 0.0,
          **kwargs: object) -> tuple[Figure, list[Axes]]:
    """n panels in rows of at most `max_cols` (plus `extra_width` inches for a legend beside
    them); the unused cells of the last row removed."""
    cols = min(n, max_cols)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(panel[0] * cols + extra_width, panel[1] * rows + 0.8),
                 layout="constrained")
    axes = list(fig.subplots(rows, cols, squeeze=False, **kwargs).ravel())
    for ax in axes[n:]:
        fig.delaxes(ax)
    return fig, axes[:n]


def add_note(fig: Figure, *notes: str | None) -> None:
    """Exclusions and caveats under the figure, as its x super-label: constrained layout makes
    room for it, so saving needs no second (bbox_inches='tight') drawing pass."""
    kept = [n for n in notes if n]
    if kept:
        width = int(fig.get_figwidth() * 17)  # characters of 7 pt text per line
        text = "\n".join(textwrap.fill(n, width, initial_indent=BULLET, subsequent_indent="  ",
                                       break_on_hyphens=False) for n in kept)
        fig.supxlabel(text, x=0.01, ha="left", fontsize=7, color="0.3", gid=NOTE_GID)


def figure_note(fig: Figure) -> str | None:
    """The caveats written under a figure, on one line ("; " between them), for the CLI."""
    for t in fig.texts:
        if t.get_gid() == NOTE_GID:
            return "; ".join(" ".join(n.split()) for n in t.get_text().split(BULLET)[1:])
    return None


def format_steps(x: float, _pos: int) -> str:
    return f"{x / 1000:g}k" if abs(x) >= 1000 else f"{x:g}"


def _final_returns(results: Results) -> pd.DataFrame:
    """p[K−1, j] of every complete run, long: method, order_id, job_id, task_id, value."""
    complete = results.complete()
    finals = complete.finals()
    k = finals.p.shape[-1]
    jobs = complete.jobs
    last, _ = complete.final_rows(finals)  # the multitask upper bound: its only row
    return pd.DataFrame({"method": np.repeat(jobs.method.to_numpy(), k),
                         "order_id": np.repeat(jobs.order_id.to_numpy(), k),
                         "job_id": np.repeat(finals.job_ids, k), "task_id": finals.task_ids.ravel(),
                         "value": last.ravel()})


def _task_axis(results: Results) -> list[str]:
    """Task ids in the order of the first order, then any others as they appear."""
    return list(dict.fromkeys(t for o in results.orders() for t in results.order_tasks(o)))


def figure_final_per_task(results: Results, methods: Sequence[str] | None = None,
                  order_id: str | None = None, *, strict: bool = False) -> Figure:
    """Fig. 2: final return on every task per method, Oracle and Random as references; all
    orders, or only `order_id`."""
    selected = results.select(methods, order_id)
    wanted = [m for m in selected.methods() if m not in REFERENCES] or selected.methods()
    pool = results.select(order_id=order_id)
    present = [r for r in REFERENCES if r in set(pool.jobs.method)]
    scope = pool.select(list(dict.fromkeys([*wanted, *present])))
    finals = _final_returns(scope)
    provenance = scope.complete().provenance_note(strict=strict)
    stats = finals.groupby(["method", "task_id"]).value.agg(["mean", "std", "count"])
    done = set(stats.index.get_level_values("method"))
    chosen = [m for m in wanted if m in done]
    if not chosen:
        raise ReportError(f"no complete run of {', '.join(wanted)} in experiment "
                          f"{results.experiment!r} yet")
    tasks = _task_axis(scope)
    x = np.arange(len(tasks))
    colour = colours(results)
    fig, axes = grid(len(chosen), 3, (max(4.0, 0.45 * len(tasks) + 1.5), 3.0), sharey=True,
                      extra_width=LEGEND_WIDTH)
    for ax, method in zip(axes, chosen, strict=True):
        own = stats.loc[method].reindex(tasks)
        runs = int(own["count"].max())
        ax.bar(x, own["mean"], yerr=own["std"] if runs > 1 else None, capsize=2,
               color=colour[method], alpha=0.85, label=method)
        for ref in present:
            if ref != method and ref in done:
                ref_colour, marker = REFERENCE_STYLE[ref]
                ax.plot(x, stats.loc[ref].reindex(tasks)["mean"], linestyle="--", marker=marker,
                        color=ref_colour, label=ref)
        performance = own["mean"].mean()
        ax.set_title(f"{method} — P = {performance:.1f}, {runs} run(s)", fontsize=9)
        ax.set_xticks(x, tasks)
        ax.axhline(0, color="0.8", linewidth=0.8, zorder=0)
    legend = {"bars: the panel's method, mean ± std over runs": Patch(color="0.6")}
    for ax in axes:
        handles, labels = ax.get_legend_handles_labels()
        legend.update((label, h) for label, h in zip(labels, handles, strict=True)
                      if label in REFERENCES)
    fig.legend(list(legend.values()), list(legend), loc="outside right center", fontsize=8)
    for ax in axes:
        ax.set_xlabel("task", fontsize=8)
    axes[0].set_ylabel("return after the last task, p[K−1, j]")
    fig.suptitle(f"{results.experiment}: final return per task (Fig. 2)")
    missing = [r for r in REFERENCES if r not in present]
    add_note(fig, scope.exclusion_note(partial=False),
          f"no {' or '.join(missing)} runs in this experiment: reference(s) not drawn"
          if missing else None, provenance)
    return fig


def _pick_order(results: Results, methods: Sequence[str] | None, order_id: str | None
                ) -> tuple[Results, str | None]:
    """The methods' jobs of one order (default: their first); a note naming the others."""
    orders = results.select(methods).orders()
    chosen = order_id or orders[0]
    selected = results.select(methods, chosen)
    others = [o for o in orders if o != chosen]
    note = (f"order {chosen!r} shown; also in this experiment: {', '.join(others)} "
            f"(choose with --order)") if others and order_id is None else None
    return selected, note


def _drawable(results: Results, selected: Results
              ) -> tuple[int, str, tuple[str, ...], Results]:
    """K, the order's name and tasks, and the jobs that can be drawn (all but failed ones)."""
    order_name = str(selected.jobs.order_id.iloc[0])
    drawn = selected.only(np.setdiff1d(selected.drawable_ids(),
                                       selected.jobs.index[selected.jobs.method == MULTITASK]))
    if drawn.jobs.empty:
        raise ReportError(f"every selected job of order {order_name!r} in experiment "
                          f"{results.experiment!r} failed; nothing to draw")
    return selected.k(), order_name, selected.order_tasks(order_name), drawn


def figure_curves(results: Results, methods: Sequence[str] | None = None,
                  order_id: str | None = None, *, strict: bool = False) -> Figure:
    """Fig. 3: each task's return along training, a panel per task, for one order."""
    selected, order_note = _pick_order(results, methods, order_id)
    k, order_name, order, drawn = _drawable(results, selected)
    provenance = drawn.provenance_note(strict=strict)
    ev = drawn.evaluations
    if ev.empty:
        raise ReportError(f"no selected job of order {order_name!r} in experiment "
                          f"{results.experiment!r} has been evaluated yet; nothing to draw")
    ev = ev.assign(method=ev.job_id.map(drawn.jobs.method))
    curves = ev.groupby(["method", "j", "x"]).mean_return.agg(["mean", "std"])
    drawable = set(curves.index.droplevel("x"))
    evaluated = drawn.jobs[drawn.jobs.index.isin(ev.job_id.unique())]  # not started: no run
    unfinished = evaluated[~evaluated.complete].method.value_counts()
    runs = evaluated.method.value_counts()
    colour = colours(results)
    span = selected.steps_per_task
    fig, axes = grid(k, 5, (3.3, 2.6), sharex=True, sharey=True, extra_width=LEGEND_WIDTH)
    for j, ax in enumerate(axes):
        ax.axvspan(j * span, (j + 1) * span, color="gold", alpha=0.15, linewidth=0)
        ax.vlines(np.arange(1, k) * span, 0, 1, transform=ax.get_xaxis_transform(),
                  colors="0.6", linestyles=":", linewidths=0.8)
        for method in drawn.methods():
            if (method, j) not in drawable:
                continue
            c = curves.loc[(method, j)]
            label, style = method, "-"
            if method in unfinished.index:
                label += f" ({unfinished[method]} of {runs[method]} runs incomplete)"
                style = "--"
            ax.plot(c.index, c["mean"], style, color=colour[method], linewidth=1.2, label=label)
            if runs[method] > 1:
                ax.fill_between(c.index, c["mean"] - c["std"].fillna(0),
                                c["mean"] + c["std"].fillna(0), color=colour[method],
                                alpha=0.12, linewidth=0)
        ax.set_title(f"task {order[j]} (trained {j + 1}/{k})", fontsize=9)
        ax.xaxis.set_major_formatter(FuncFormatter(format_steps))
        ax.set_xlim(0, k * span)
    for ax in axes[-min(k, 5):]:
        ax.set_xlabel("environment steps", fontsize=8)
    for ax in axes[::5]:
        ax.set_ylabel("return", fontsize=8)
    legend = {}
    for ax in axes:
        handles, labels = ax.get_legend_handles_labels()
        legend.update(zip(labels, handles, strict=True))
    fig.legend(list(legend.values()), list(legend), loc="outside right center", fontsize=8)
    fig.suptitle(f"{results.experiment}: return on each task along training, order "
                 f"{order_name} (Fig. 3)\nshaded: the task's own training; "
                 f"dotted: task boundaries; bands: ± std over runs", fontsize=10)
    add_note(fig, selected.exclusion_note(partial=True), order_note, provenance)
    return fig


def figure_orders(results: Results, methods: Sequence[str] | None = None,
                  order_id: str | None = None, *, strict: bool = False) -> Figure:
    """Fig. 4: P per method, one bar per task order (mean over seeds, error bar = std)."""
    selected = results.select(methods, order_id)
    finals = _final_returns(selected)
    provenance = selected.complete().provenance_note(strict=strict)
    per_run = finals.groupby(["method", "order_id", "job_id"]).value.mean().rename("P")
    stats = per_run.groupby(["method", "order_id"]).agg(["mean", "std", "count"])
    chosen = [m for m in selected.methods() if m in stats.index.get_level_values("method")]
    orders = [o for o in selected.orders() if o in stats.index.get_level_values("order_id")]
    x = np.arange(len(chosen))
    width = 0.8 / len(orders)
    fig = Figure(figsize=(max(6.0, 0.9 * len(chosen) + 2), 4.0), layout="constrained")
    ax = fig.subplots()
    for n, order in enumerate(orders):
        cells = stats.reindex([(m, order) for m in chosen])
        ax.bar(x + (n - (len(orders) - 1) / 2) * width, cells["mean"].to_numpy(), width,
               yerr=cells["std"].to_numpy(), capsize=2, color=f"C{n % 10}", label=order)
    ax.set_xticks(x, chosen)
    ax.axhline(0, color="0.6", linewidth=0.8)
    ax.set_ylabel("P = mean_j p[K−1, j]  (mean ± std over seeds)")
    ax.set_xlabel("method")
    ax.legend(title="task order", fontsize=8)
    ax.set_title(f"{results.experiment}: P per method and task order (Fig. 4)")
    add_note(fig, selected.exclusion_note(partial=False),
          "one task order only: Fig. 4 compares orders" if len(orders) == 1 else None,
          provenance)
    return fig


def figure_matrix(results: Results, methods: Sequence[str] | None = None,
                  order_id: str | None = None, *, strict: bool = False) -> Figure:
    """The mean p[i, j] heatmap per method for one order; unfinished runs count where they got."""
    selected, order_note = _pick_order(results, methods, order_id)
    k, order_name, order, drawn = _drawable(results, selected)
    provenance = drawn.provenance_note(strict=strict)
    finals = drawn.finals()
    owners = drawn.jobs.method.to_numpy()
    started = ~np.isnan(finals.p).all(axis=(1, 2))  # a queued job is no run
    runs = {m: (owners == m) & started for m in drawn.methods()}
    runs = {m: mine for m, mine in runs.items() if mine.any()}
    means = {m: _nanmean(finals.p[mine]) for m, mine in runs.items()}
    if not means:
        raise ReportError(f"no final evaluation written yet in experiment "
                          f"{results.experiment!r}; nothing to draw")
    values = np.concatenate([v[~np.isnan(v)] for v in means.values()])
    vmin, vmax = float(values.min()), float(values.max())
    fig, axes = grid(len(means), 4, (3.4, 3.2))
    cmap = colormaps["viridis"].with_extremes(bad="0.85")
    image = None
    for ax, (method, mean) in zip(axes, means.items(), strict=True):
        image = ax.imshow(np.ma.masked_invalid(mean), vmin=vmin, vmax=vmax, cmap=cmap)
        ax.set_xticks(range(k), order, fontsize=7)
        ax.set_yticks(range(k), order, fontsize=7)
        ax.set_xlabel("evaluated on task j", fontsize=8)
        ax.set_ylabel("after training task i", fontsize=8)
        n = int(runs[method].sum())
        incomplete = int((runs[method] & ~drawn.jobs.complete.to_numpy()).sum())
        ax.set_title(f"{method} ({n} run(s)" + (f", {incomplete} incomplete)" if incomplete
                                                else ")"), fontsize=9)
        if len(means) * k * k <= ANNOTATED_CELLS:
            _annotate(ax, mean, vmin, vmax)
    fig.colorbar(image, ax=axes, label="mean return p[i, j]", shrink=0.8)
    fig.suptitle(f"{results.experiment}: p[i, j] per method, order "
                 f"{order_name} (grey: not evaluated yet)", fontsize=10)
    add_note(fig, selected.exclusion_note(partial=True), order_note, provenance)
    return fig


def _nanmean(stack: np.ndarray) -> np.ndarray:
    """Mean over runs ignoring NaN, NaN where no run has a value (without a warning)."""
    count = (~np.isnan(stack)).sum(axis=0)
    total = np.nansum(stack, axis=0)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _annotate(ax: Axes, mean: np.ndarray, vmin: float, vmax: float) -> None:
    middle = (vmin + vmax) / 2
    for (i, j), v in np.ndenumerate(mean):
        if not np.isnan(v):
            ax.text(j, i, f"{v:.0f}", ha="center", va="center", fontsize=6,
                    color="black" if v > middle else "white")


def figure(name: str, results: Results, methods: Sequence[str] | None = None,
           order_id: str | None = None, *, strict: bool = False, threshold: float = THRESHOLD
           ) -> Figure:
    """The figure the CLI's `--fig NAME` draws. `order_id` restricts Figs. 2 and 4 to one order
    and chooses the order of Fig. 3 and the matrix (default: the experiment's first). Under it,
    a note when its jobs were computed by mixed code or setups; strict: a ReportError."""
    if name == "learning":  # these modules draw with this one's helpers
        from lrlbench.report.learning import figure_learning

        return figure_learning(results, threshold)
    if name == "drift":
        from lrlbench.report.drift import figure_drift

        return figure_drift(results, methods, order_id, strict=strict)
    if name == "profiles":
        from lrlbench.report.comparisons import figure_profiles

        return figure_profiles(results, methods, order_id, strict=strict, threshold=threshold)
    draw = dict(zip(FIGURES[:4], (figure_final_per_task, figure_curves, figure_orders,
                                  figure_matrix), strict=True)).get(name)
    if draw is None:
        raise ReportError(f"unknown figure {name!r}; valid: {', '.join(FIGURES)}")
    return draw(results, methods, order_id, strict=strict)

