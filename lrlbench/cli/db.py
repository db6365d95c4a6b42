"""`lrlbench db upgrade | info`: migrate a results database, and say what it is."""

from __future__ import annotations

import typer
from rich.table import Table

from lrlbench.cli.common import UserError, console
from lrlbench.cli.run import DEFAULT_DB, DbOption, db_url

app = typer.Typer(help="The results database: schema upgrades and information.",
                  no_args_is_help=True)


@app.command()
def upgrade(db: DbOption = DEFAULT_DB) -> None:
    """Migrate the database to this lrlbench's schema (an SQLite file is backed up first)."""
    from lrlbench.db.store import DatabaseError, Store

    try:
        store = Store(db_url(db))
        before, after = store.upgrade()
    except DatabaseError as e:
        raise UserError(str(e)) from None
    if before == after:
        console.print(f"{store.display_url}: already at schema {after}", highlight=False)
    elif before is None:
        console.print(f"{store.display_url}: created at schema {after}", highlight=False)
    else:
        backup = " (backup: " + store.url.removeprefix("sqlite:///") + f".schema{before}.bak)" \
            if store.backend == "sqlite" else ""
        console.print(f"{store.display_url}: upgraded from schema {before} to {after}{backup}",
                      highlight=False)


@app.command()
def info(db: DbOption = DEFAULT_DB) -> None:
    """Schema version, server, and package versions of a results database (changes nothing)."""
    from lrlbench.db.store import DatabaseError, Store

    try:
        details = Store(db_url(db)).info()
    except DatabaseError as e:
        raise UserError(str(e)) from None
    table = Table(show_header=False, box=None)
    for key, value in details.items():
        table.add_row(key, value)
    console.print(table)
