"""`lrlbench export`: every job's evaluations and training log, with its config as parameters,
to CSV files, TensorBoard event files or an MLflow tracking server; idempotent. Read-only on
the results database."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lrlbench.cli.common import DEFAULT_DB, DbOption, UserError, console, db_url


def export(
    to: Annotated[str, typer.Option("--to", help="csv, tensorboard or mlflow.")],
    target: Annotated[str, typer.Argument(help="A directory (csv, tensorboard) or an MLflow "
                                          "tracking URI (e.g. sqlite:///mlflow.db).")],
    experiment: Annotated[str | None, typer.Option(
        "--experiment", help="Experiment name (default: the latest).")] = None,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Copy an experiment's results to a tracker; exporting again does not duplicate."""
    from lrlbench.report.export import (
        TARGETS,
        ExportError,
        collect,
        export_csv,
        export_mlflow,
        export_tensorboard,
    )

    if to not in TARGETS:
        raise UserError(f"unknown --to {to!r}; valid: {', '.join(TARGETS)}")
    try:
        name, jobs = collect(db_url(db), experiment)
        if to == "csv":
            written = len(export_csv(name, jobs, Path(target)))
        elif to == "tensorboard":
            written = len(export_tensorboard(name, jobs, Path(target)))
        else:
            written = len(export_mlflow(name, jobs, target))
    except ExportError as e:
        raise UserError(str(e)) from None
    scalars = sum(len(j.scalars) for j in jobs)
    console.print(f"exported experiment {name}: {len(jobs)} job(s), {scalars} scalar(s) to "
                  f"{to} {target} ({written} {'file' if to == 'csv' else 'run'}(s))",
                  highlight=False, soft_wrap=True)
