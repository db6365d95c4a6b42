"""`lrlbench db upgrade | info | snapshot`: migrate a results database, say what it is, and copy
it consistently while it is being written."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from lrlbench.cli.common import DEFAULT_DB, DbOption, UserError, console, db_url

if TYPE_CHECKING:
    from lrlbench.db import Store

app = typer.Typer(help="The results database: schema upgrades, information and snapshots.",
                  no_args_is_help=True)


@app.command()
def upgrade(db: DbOption = DEFAULT_DB) -> None:
    """Migrate the database to this lrlbench's schema (an SQLite file is backed up first)."""
    from lrlbench.db import DatabaseError
    from lrlbench.db.schema import backup_path

    try:
        store = _existing(db, writable=True)
        if store.schema_version() is None:
            raise UserError(f"{store.display_url} holds no lrlbench results (no tables yet); "
                            "nothing to upgrade: results are written by lrlbench run")
        before, after = store.upgrade()
    except DatabaseError as e:
        raise UserError(str(e)) from None
    if before == after:
        console.print(f"{store.display_url}: already at schema {after}", highlight=False)
    else:
        backup = backup_path(store, before)
        console.print(f"{store.display_url}: upgraded from schema {before} to {after}"
                      + (f" (backup: {backup})" if backup else ""), highlight=False)


@app.command()
def info(db: DbOption = DEFAULT_DB) -> None:
    """Schema version, server, package versions, and the code revisions that computed each
    experiment's jobs (changes nothing)."""
    from lrlbench.db import SCHEMA_VERSION, DatabaseError
    from lrlbench.db.provenance import counted

    try:
        store = _existing(db, writable=False)
        details = store.info()
        if store.schema_version() == SCHEMA_VERSION:  # older: revisions only after upgrade
            for name in store.experiment_names():
                jobs = store.result_jobs(store.experiment_id(name))
                revisions = counted(j.provenance.revision for j in jobs if j.provenance)
                details[f"revisions of {name}"] = revisions or "no job run yet"
    except DatabaseError as e:
        raise UserError(str(e)) from None
    table = Table(show_header=False, box=None)
    for key, value in details.items():
        table.add_row(key, value)
    console.print(table)


@app.command()
def snapshot(
    dest: Annotated[Path, typer.Argument(help="The SQLite file to write.")],
    db: DbOption = DEFAULT_DB,
    replace: Annotated[bool, typer.Option(
        "--replace", help="Replace DEST if it is an lrlbench database.")] = False,
) -> None:
    """Copy a SQLite results database to DEST, consistent even while workers write to it
    (SQLite's online backup; DEST appears complete or not at all)."""
    from lrlbench.db import DatabaseError, JobState
    from lrlbench.db.snapshot import snapshot as take_snapshot

    try:
        store = _existing(db, writable=False)
        states = take_snapshot(store, dest, replace=replace)
    except DatabaseError as e:
        raise UserError(str(e)) from None
    counts = ", ".join(f"{n} {state}" for state, n in sorted(states.items())) or "no jobs"
    running = states[JobState.RUNNING]
    note = (f"; the {running} running are copied as running (their workers go on in the "
            "source)" if running else "")
    console.print(f"{store.display_url} → {dest}: {counts}{note}", highlight=False,
                  soft_wrap=True)


def _existing(db: str, *, writable: bool) -> Store:
    """A Store on a database that exists (these commands never create one), SQLite's
    quick_check passed; read-only unless `writable`, so `info` cannot change a byte."""
    from lrlbench.db import Store
    from lrlbench.db.store import refuse_missing

    url = db_url(db)
    refuse_missing(url)  # DatabaseError: the caller's one line
    store = Store(url, read_only=not writable)
    store.check_integrity()
    return store
