"""Terminal tables that fit the terminal: low-priority columns are dropped, never cut short.

Rich shrinks a too-wide table by cutting every cell to a few letters and "…" ("basel…",
"forw…"), which makes a table in a pipe or an 80-column terminal unreadable. `fitted` instead
measures the table at its natural width and, while it is wider than the terminal, leaves out
the column of lowest priority (the highest number) while even its narrowest form (every cell
wrapped at its spaces) is too wide, saying in the caption which columns were left out.
Priority-0 columns (method, task, state) are never dropped and never wrapped; other cells
fold onto a second line rather than lose characters. `text_table` renders the same rows as
md, csv, latex or json.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass

import pandas as pd
from rich import box
from rich.console import Console
from rich.measure import Measurement
from rich.table import Table
from rich.text import Text

WIDE = 10_000  # a width nothing reaches, to measure a table unconstrained


@dataclass(frozen=True)
class Column:
    """A column's header, alignment and priority (0: always shown; higher: dropped first).
    `wrap`: a priority-0 column whose cells may fold at their spaces (an error message)
    rather than widen the table past the terminal."""

    header: str
    priority: int = 1
    justify: str = "right"
    wrap: bool = False


def fitted(title: str, columns: Sequence[Column],
           sections: Sequence[tuple[str | None, Sequence[Sequence[str]]]],
           notes: Sequence[str], width: int,
           hint: str = "a wider terminal, --format md/csv or --out shows them",
           borders: box.Box = box.SIMPLE_HEAD) -> Table:
    """A table of `sections` (an optional bold heading row, then rows of cells, one per
    column) no wider than `width` where dropping columns can make it so; `hint` says in the
    note how to see the dropped columns, `borders` is the rich box (status keeps its
    column rules)."""
    shown = list(range(len(columns)))
    droppable = sorted((c for c in shown if columns[c].priority > 0),
                       key=lambda c: (-columns[c].priority, -c))
    console = Console(width=WIDE, color_system=None)
    table = _build(title, columns, shown, sections, notes, borders)
    while droppable and _narrowest(console, table) > width:
        shown.remove(droppable.pop(0))
        left_out = [columns[c].header for c in range(len(columns)) if c not in shown]
        note = f"left out to fit {width} columns: {', '.join(left_out)} ({hint})"
        table = _build(title, columns, shown, sections, [*notes, note], borders)
    return table


def _narrowest(console: Console, table: Table) -> int:
    """The table's width with every wrappable cell wrapped at its spaces."""
    return Measurement.get(console, console.options.update_width(WIDE), table).minimum


def _build(title: str, columns: Sequence[Column], shown: list[int],
           sections: Sequence[tuple[str | None, Sequence[Sequence[str]]]],
           notes: Sequence[str], borders: box.Box) -> Table:
    out = Table(title=title, caption="\n".join(notes) or None, box=borders,
                caption_justify="left")
    for c in shown:
        column = columns[c]
        out.add_column(column.header, justify=column.justify,  # type: ignore[arg-type]
                       no_wrap=column.priority == 0 and not column.wrap, overflow="fold")
    for n, (heading, rows) in enumerate(sections):
        if n:
            out.add_section()
        if heading is not None:
            out.add_row(Text(heading, style="bold"))
        for row in rows:
            out.add_row(*(Text(row[c]) for c in shown))
    return out


def text_table(title: str, headers: Sequence[str], rows: Sequence[Sequence[str]],
               frame: pd.DataFrame, notes: Sequence[str], fmt: str) -> str:
    """A report table as md or latex (the displayed cells) or csv or json (the numbers of
    `frame`, NaN as empty / null), the notes under it (json: a list)."""
    if fmt == "csv":
        return frame.to_csv(index=False)
    if fmt == "json":
        records = [{k: (None if isinstance(v, float) and math.isnan(v) else v)
                    for k, v in r.items()} for r in frame.to_dict("records")]
        return json.dumps({"title": title, "rows": records, "notes": list(notes)}, indent=2,
                          allow_nan=False, default=str) + "\n"
    if fmt == "md":
        lines = [f"**{title}**", "", "| " + " | ".join(headers) + " |",
                 "|" + "|".join(["---"] + ["---:"] * (len(headers) - 1)) + "|"]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines + [f"\n_{n}_" for n in notes]) + "\n"
    if fmt == "latex":
        lines = [f"% {title}", r"\begin{tabular}{l" + "r" * (len(headers) - 1) + "}",
                 r"\toprule", " & ".join(tex(h) for h in headers) + r" \\", r"\midrule"]
        lines += [" & ".join(tex(c) for c in r) + r" \\" for r in rows]
        lines += [r"\bottomrule", r"\end{tabular}"] + [r"\par\footnotesize " + tex(n)
                                                       for n in notes]
        return "\n".join(lines) + "\n"
    raise ValueError(f"unknown format {fmt!r}; valid: md, csv, latex, json")


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
        "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
        "−": "-", "†": r"\textdagger{}", "Δ": r"$\Delta$", "ρ": r"$\rho$"}


def tex(text: str) -> str:
    """LaTeX-escaped text (booktabs tables need \\usepackage{booktabs})."""
    return "".join(_TEX.get(c, c) for c in text)


def number(x: float | None, digits: int = 2) -> str:
    """A displayed number; 'n/a' where undefined."""
    return "n/a" if x is None or math.isnan(x) else f"{x:.{digits}f}"
