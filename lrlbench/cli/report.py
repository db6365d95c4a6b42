"""`lrlbench report`: Table 1 or one of Figs. 2–4 (or the p[i, j] matrix) from the database.

Read-only: the database is never created or modified. Everything that leaves nothing to show
(no database, no experiment, no complete run, mixed numbers of tasks; with --strict, jobs of
mixed code or setups) is a one-line UserError.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

from lrlbench.cli.common import UserError, console, console_err
from lrlbench.cli.run import DEFAULT_DB, DbOption, db_url

if TYPE_CHECKING:
    from lrlbench.report.frames import Results


def report(
    table: Annotated[bool, typer.Option("--table", help="Table 1: P per method (mean, std, "
                                        "IQM with 95 % CI), BWT, FWT, forgetting, success.")]
    = False,
    fig: Annotated[str | None, typer.Option(
        "--fig", help="2: final return per task; 3: return along training, a panel per task; "
        "4: P per task order; matrix: heatmap of the mean p(i, j) per method.")] = None,
    experiment: Annotated[str | None, typer.Option(
        "--experiment", help="Experiment name (default: the latest).")] = None,
    algo: Annotated[list[str] | None, typer.Option(
        "--algo", help="Only this method (repeatable; default: all).")] = None,
    order: Annotated[str | None, typer.Option(
        "--order", help="Task order id: restricts the table and Figs. 2 and 4; chooses the "
        "order of Fig. 3 and the matrix (default: the experiment's first).")] = None,
    fmt: Annotated[str, typer.Option("--format", help="Table format: rich, md, csv, latex or "
                                     "json.")] = "rich",
    out: Annotated[Path | None, typer.Option(
        "--out", help="Write here (table: any file; figure: .png, .svg or .pdf, default "
        "figN.png).", dir_okay=False)] = None,
    db: DbOption = DEFAULT_DB,
    strict: Annotated[bool, typer.Option(
        "--strict", help="Refuse (exit 2) to aggregate jobs computed by more than one code "
        "revision, a dirty tree, or on different machines, devices or precisions.")] = False,
) -> None:
    """Table 1 or one figure of an experiment; works on partial results."""
    from lrlbench.report.figures import FIGURES, check_path
    from lrlbench.report.frames import ReportError, load_results
    from lrlbench.report.tables import FORMATS

    if table == (fig is not None):
        raise UserError(f"choose one of --table or --fig {'|'.join(FIGURES)}")
    if fig is not None and fig not in FIGURES:
        raise UserError(f"unknown figure {fig!r}; valid: {', '.join(FIGURES)}")
    if fmt not in FORMATS:
        raise UserError(f"unknown format {fmt!r}; valid: {', '.join(FORMATS)}")
    if fig is not None and fmt != "rich":
        raise UserError("--format applies to --table; a figure's format is --out's suffix "
                        "(.png, .svg, .pdf)")
    if out is not None and not out.absolute().parent.is_dir():
        raise UserError(f"cannot write {out}: {out.absolute().parent} is not a directory")
    methods = None if not algo or "all" in algo else list(dict.fromkeys(algo))
    try:
        if fig is not None:
            out = check_path(out or Path("matrix.png" if fig == "matrix" else f"fig{fig}.png"))
        results = load_results(db_url(db), experiment, periodic=fig == "3")
        if fig is not None:
            _figure(results, methods, order, fig, out, strict)
        else:
            _table(results, methods, order, fmt, out, strict)
    except ReportError as e:
        raise UserError(str(e)) from None


def _table(results: Results, methods: list[str] | None, order: str | None, fmt: str,
           out: Path | None, strict: bool) -> None:
    from lrlbench.report.tables import method_table, render, rich_table

    t = method_table(results, methods, order, strict=strict)
    if fmt == "rich":
        if out is None:
            console.print(rich_table(t))
            return
        with out.open("w") as f:
            Console(file=f, width=200, color_system=None).print(rich_table(t))
    else:
        text = render(t, fmt)
        if out is None:
            typer.echo(text, nl=False)
            if fmt in ("csv", "json"):  # keep stdout parseable
                for note in t.notes:
                    console_err.print(f"note: {note}", highlight=False, soft_wrap=True)
            return
        out.write_text(text)
    console.print(f"wrote {out} (table, {len(t.frame)} method(s), K = {t.k})",
                  highlight=False, soft_wrap=True)
    for note in t.notes:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)


def _figure(results: Results, methods: list[str] | None, order: str | None, name: str,
            path: Path, strict: bool) -> None:
    from lrlbench.report.figures import figure, figure_note, save_figure

    drawn = figure(name, results, methods, order, strict=strict)
    save_figure(drawn, path)
    panels = sum(ax.get_label() != "<colorbar>" for ax in drawn.axes)
    label = "the matrix" if name == "matrix" else f"Fig. {name}"
    console.print(f"wrote {path} ({label}, {panels} panel(s), experiment "
                  f"{results.experiment})", highlight=False, soft_wrap=True)
    note = figure_note(drawn)
    if note:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
