"""`lrlbench report`: Table 1 (alone or beside the paper's or another database's), the
reference runs' learning table, the calibrated protocol they support, the per-task
forgetting table, rliable's comparisons, the paper's claims tested, or one figure.

Read-only: the database is never created or modified. Everything that leaves nothing to show
(no database, no experiment, no complete run, mixed numbers of tasks; with --strict, jobs of
mixed code or setups) is a one-line UserError.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.table import Table

from lrlbench.cli.common import DEFAULT_DB, DbOption, UserError, console, console_err, db_url

if TYPE_CHECKING:
    import pandas as pd

    from lrlbench.report.frames import Results


def report(
    table: Annotated[bool, typer.Option("--table", help="Table 1: P final and P best (post "
                                        "hoc) per method, IQM with 95 % CI, BWT, zero-shot "
                                        "FWT, Continual World's FT, forgetting, success.")]
    = False,
    fig: Annotated[str | None, typer.Option(
        "--fig", help="2: final return per task; 3: return along training, a panel per task; "
        "4: P per task order; matrix: heatmap of the mean p(i, j) per method; learning: the "
        "reference runs' curves; drift: policy drift against forgetting; profiles: performance "
        "profiles of final return / --threshold.")] = None,
    learning: Annotated[bool, typer.Option(
        "--learning", help="Per task of the reference runs: first step reaching --threshold, "
        "best and final return, final success, over seeds.")] = False,
    forgetting: Annotated[bool, typer.Option(
        "--forgetting", help="Per method and task: forgetting F_j (--forgetting-measure), "
        "and Table 1's mean.")] = False,
    comparisons: Annotated[bool, typer.Option(
        "--comparisons", help="rliable's optimality gap per method and probability of "
        "improvement per pair, 95 % CIs, on final return / --threshold.")] = False,
    calibrate: Annotated[bool, typer.Option(
        "--calibrate", help="From the reference runs: the --calibrate-tasks fastest learners, "
        "the steps at which every seed passes --threshold, and the final evaluation episodes "
        "a p needs (standard error ≤ 5 % of the task's return range).")] = False,
    claims: Annotated[bool, typer.Option(
        "--claims", help="The paper's claims (§6.3, §7), each a statistic with a 95 % "
        "Welch interval and a verdict: supported, contradicted or not resolvable.")] = False,
    calibrate_tasks: Annotated[int, typer.Option(
        "--calibrate-tasks", help="Tasks of the calibrated protocol.")] = 3,
    threshold: Annotated[float, typer.Option(
        "--threshold", help="Return that counts as learned (--learning, --calibrate, "
        "--claims, --fig learning); the score unit of --comparisons and --fig profiles.")]
    = 900.0,
    forgetting_measure: Annotated[str, typer.Option(
        "--forgetting-measure", help="'max': max over l in [j, K−1) of p(l, j) − p(K−1, j), "
        "mean over the K−1 earlier tasks (Chaudhry et al.); 'cw': p(j, j) − p(K−1, j), mean "
        "over all K (Continual World; it equals −BWT·(K−1)/K).")] = "max",
    ft_basis: Annotated[str, typer.Option(
        "--ft-basis", help="Continual World's FT on 'return' (normalised by the random and "
        "reference runs) or 'success'.")] = "return",
    against: Annotated[str | None, typer.Option(
        "--against", help="With --table: 'paper' (the paper's Table 1 and Spearman's rho) or "
        "DB_URL[:EXPERIMENT] (P differences with Welch 95 % intervals; same protocol).")] = None,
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
    """Table 1 (alone or beside another), one figure, or one of the other reports of an
    experiment (see the modes above); works on partial results."""
    from lrlbench.report.figures import check_path
    from lrlbench.report.frames import ReportError, load_results

    _check_options((table, fig, learning, forgetting, comparisons, calibrate, claims),
                   forgetting_measure, ft_basis, against, fmt, out)
    _check_scope(table, fig, learning, calibrate, claims, against, algo=bool(algo),
                 order=order is not None, strict=strict)
    methods = None if not algo or "all" in algo else list(dict.fromkeys(algo))
    try:
        if fig is not None:
            out = check_path(out or Path("matrix.png" if fig == "matrix" else f"fig{fig}.png"))
        results = load_results(db_url(db), experiment,
                               periodic=table or learning or calibrate or claims
                               or fig in ("3", "learning"))
        if fig is not None:
            _figure(results, methods, order, fig, out, strict, threshold)
        elif learning:
            from lrlbench.report.learning import HEADERS, learning_table

            t = learning_table(results, threshold)
            _emit(t.title, HEADERS, t.cells(), t.frame, [n for n in (t.note,) if n], fmt, out)
        elif calibrate:
            from lrlbench.report import calibrate as cal

            c = cal.calibrate(results, n_tasks=calibrate_tasks, threshold=threshold)
            _emit(c.title, cal.HEADERS, c.cells(), c.frame, c.notes(), fmt, out)
        elif claims:
            _claims(results, order, threshold, fmt, out)
        elif forgetting:
            _forgetting(results, methods, order, forgetting_measure, fmt, out, strict)
        elif comparisons:
            _comparisons(results, methods, order, threshold, fmt, out, strict)
        elif against is not None:
            _against(results, methods, order, against, fmt, out)
        else:
            _table(results, methods, order, fmt, out, strict, forgetting_measure, ft_basis)
    except ReportError as e:
        raise UserError(str(e)) from None


def _check_options(mode: tuple[bool, str | None, bool, bool, bool, bool, bool],
                   forgetting_measure: str,
                   ft_basis: str, against: str | None, fmt: str, out: Path | None) -> None:
    """One mode (--table, --fig, --learning, --forgetting, --comparisons, --calibrate,
    --claims), and every value valid for it, before any database is opened."""
    from lrlbench.metrics import FORGETTING_MEASURES
    from lrlbench.report.figures import FIGURES
    from lrlbench.report.tables import FORMATS
    from lrlbench.report.transfer import BASES

    table, fig = mode[0], mode[1]
    modes = [n for n, on in zip(("--table", "--fig", "--learning", "--forgetting",
                                 "--comparisons", "--calibrate", "--claims"), mode, strict=True)
             if on not in (False, None)]
    if len(modes) != 1:
        raise UserError(f"choose one of --table, --fig {'|'.join(FIGURES)}, --learning, "
                        f"--forgetting, --comparisons, --calibrate or --claims")
    if fig is not None and fig not in FIGURES:
        raise UserError(f"unknown figure {fig!r}; valid: {', '.join(FIGURES)}")
    if fmt not in FORMATS:
        raise UserError(f"unknown format {fmt!r}; valid: {', '.join(FORMATS)}")
    if forgetting_measure not in FORGETTING_MEASURES:
        raise UserError(f"unknown --forgetting-measure {forgetting_measure!r}; valid: "
                        f"{', '.join(FORGETTING_MEASURES)}")
    if ft_basis not in BASES:
        raise UserError(f"unknown --ft-basis {ft_basis!r}; valid: {', '.join(BASES)}")
    if against is not None and not table:
        raise UserError("--against applies to --table")
    if forgetting_measure != "max" and not ((table and against is None) or mode[3]):
        raise UserError("--forgetting-measure applies to --table (without --against) and "
                        "--forgetting")
    if fig is not None and fmt != "rich":
        raise UserError("--format applies to tables; a figure's format is --out's suffix "
                        "(.png, .svg, .pdf)")
    if out is not None and not out.absolute().parent.is_dir():
        raise UserError(f"cannot write {out}: {out.absolute().parent} is not a directory")


def _check_scope(table: bool, fig: str | None, learning: bool, calibrate: bool, claims: bool,
                 against: str | None, *, algo: bool, order: bool, strict: bool) -> None:
    """Refuse a selection the chosen mode would silently ignore: the reference runs' reports
    (--learning, --calibrate, --fig learning) read every task of every reference job, the
    claims name their methods themselves, and only Table 1, the forgetting table, the figures
    and the comparisons check provenance (--strict)."""
    reference = learning or calibrate or fig == "learning"
    mode = ("--learning" if learning else "--calibrate" if calibrate else
            "--fig learning" if fig == "learning" else "--claims" if claims else
            "--table --against" if table and against is not None else None)
    ignored = [name for name, given, applies in (
        ("--algo", algo, not (reference or claims)),
        ("--order", order, not reference),
        ("--strict", strict, mode is None)) if given and not applies]
    if ignored:
        verb = "does" if len(ignored) == 1 else "do"
        raise UserError(f"{' and '.join(ignored)} {verb} not apply to {mode}")


def _emit(title: str, headers: Sequence[str], cells: list[list[str]], frame: pd.DataFrame,
          notes: list[str], fmt: str, out: Path | None) -> None:
    """A report table other than Table 1, on the terminal (fitted to it) or as text."""
    from lrlbench.report.render import Column, fitted, text_table

    if fmt == "rich":
        columns = [Column(h, 0 if n == 0 else 1, "left" if n == 0 else "right")
                   for n, h in enumerate(headers)]
        rich = fitted(title, columns, [(None, cells)], notes,
                      console.width if out is None else 200)
        if _print_or_write(rich, out):
            return
    else:
        text = text_table(title, headers, cells, frame, notes, fmt)
        if out is None:
            typer.echo(text, nl=False)
            return
        out.write_text(text)
    console.print(f"wrote {out} ({len(cells)} row(s))", highlight=False, soft_wrap=True)


def _forgetting(results: Results, methods: list[str] | None, order: str | None, measure: str,
                fmt: str, out: Path | None, strict: bool) -> None:
    from lrlbench.report.render import number
    from lrlbench.report.tables import forgetting_table

    frame, notes = forgetting_table(results, methods, order, measure, strict=strict)
    cells = [[str(m), *(number(v) for v in row)] for m, row in zip(
        frame.index, frame.to_numpy(), strict=True)]
    _emit(f"experiment {results.experiment}: forgetting F_j per task and its mean, over "
          f"complete runs", ("method", *map(str, frame.columns)), cells,
          frame.reset_index(names="method"),
          [*notes, "n/a: the task was last in every run (nothing after it to forget by)"], fmt,
          out)


def _comparisons(results: Results, methods: list[str] | None, order: str | None,
                 threshold: float, fmt: str, out: Path | None, strict: bool) -> None:
    """rliable's comparisons as a table (one section of gaps, one of pairs)."""
    from lrlbench.report.comparisons import HEADERS, PRIORITIES, comparisons_table
    from lrlbench.report.render import Column, fitted

    c = comparisons_table(results, methods, order, threshold=threshold, strict=strict)
    if fmt != "rich":
        _emit(c.title, HEADERS, c.cells, c.frame, c.notes, fmt, out)
        return
    columns = [Column(h, p, "left" if p == 0 else "right")
               for h, p in zip(HEADERS, PRIORITIES, strict=True)]
    rich = fitted(c.title, columns, [(None, s) for s in c.sections], c.notes,
                  console.width if out is None else 200)
    if _print_or_write(rich, out):
        return
    console.print(f"wrote {out} ({len(c.cells)} row(s))", highlight=False, soft_wrap=True)


def _claims(results: Results, order: str | None, threshold: float, fmt: str,
            out: Path | None) -> None:
    """The claims' verdicts; on the terminal one section per claim, its tests as rows."""
    from lrlbench.report.claims import HEADERS, claims_table
    from lrlbench.report.render import Column, fitted

    c = claims_table(results, order, threshold=threshold)
    if fmt != "rich":
        _emit(c.title, HEADERS, c.cells(), c.frame, c.notes, fmt, out)
        return
    sections: dict[str, list[list[str]]] = {}
    for row in c.cells():
        sections.setdefault(row[0], []).append(row[1:])
    columns = [Column("test", 0, "left", wrap=True), Column("basis", 3, "left"),
               Column("estimate [95 % CI]", 1), Column("bound", 2), Column("runs", 2),
               Column("verdict", 0, "left", wrap=True)]
    rich = fitted(c.title, columns, list(sections.items()), c.notes,
                  console.width if out is None else 200)
    if _print_or_write(rich, out):
        return
    console.print(f"wrote {out} ({len(c.verdicts)} test(s))", highlight=False, soft_wrap=True)


def _against(results: Results, methods: list[str] | None, order: str | None, against: str,
             fmt: str, out: Path | None) -> None:
    from lrlbench.report.compare import (
        PAPER,
        against_paper,
        against_results,
        split_against,
    )
    from lrlbench.report.frames import load_results

    if against == PAPER:
        c = against_paper(results, methods, order)
    else:
        url, name = split_against(against)
        c = against_results(results, load_results(db_url(url), name, periodic=False),
                            methods, order)
    _emit(c.title, c.headers, c.cells, c.frame, c.notes, fmt, out)


def _table(results: Results, methods: list[str] | None, order: str | None, fmt: str,
           out: Path | None, strict: bool, forgetting_measure: str, ft_basis: str) -> None:
    from lrlbench.report.tables import method_table, render, rich_table

    t = method_table(results, methods, order, strict=strict,
                     forgetting_measure=forgetting_measure, ft_basis=ft_basis)
    if fmt == "rich":
        if out is None:
            console.print(rich_table(t, console.width))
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
            path: Path, strict: bool, threshold: float) -> None:
    from lrlbench.report.figures import figure, figure_note, save_figure

    drawn = figure(name, results, methods, order, strict=strict, threshold=threshold)
    save_figure(drawn, path)
    panels = sum(ax.get_label() != "<colorbar>" for ax in drawn.axes)
    label = {"matrix": "the matrix", "learning": "the learning curves",
             "drift": "policy drift against forgetting",
             "profiles": "performance profiles"}.get(name, f"Fig. {name}")
    console.print(f"wrote {path} ({label}, {panels} panel(s), experiment "
                  f"{results.experiment})", highlight=False, soft_wrap=True)
    note = figure_note(drawn)
    if note:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)


def _print_or_write(rich: Table, out: Path | None) -> bool:
    """Print a terminal table (True: nothing more to say), or write it 200 columns wide."""
    if out is None:
        console.print(rich)
        return True
    with out.open("w") as f:
        Console(file=f, width=200, color_system=None).print(rich)
    return False
