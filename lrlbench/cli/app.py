"""The `lrlbench` command line. Heavy libraries (torch, MuJoCo) load inside commands only, so
`lrlbench --help` stays instant."""

from __future__ import annotations

import typer

from lrlbench.cli import db, episode, export, report, run, tasks, train
from lrlbench.cli.common import UserError, console_err

app = typer.Typer(
    name="lrlbench",
    help="Lifelong reinforcement learning benchmark on D'Claw valve-turning tasks.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
app.add_typer(tasks.app, name="tasks")
app.add_typer(db.app, name="db")
app.command("train")(train.train)
app.command("run")(run.run)
app.command("resume")(run.resume)
app.command("status")(run.status)
app.command("report")(report.report)
app.command("export")(export.export)
app.command("render-episode")(episode.render_episode)


def main() -> None:
    """Entry point: user errors become one red line and exit code 2."""
    try:
        app()
    except UserError as e:
        console_err.print(f"[bold red]error:[/] {e}", highlight=False, soft_wrap=True)
        raise SystemExit(2) from None
