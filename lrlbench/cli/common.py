"""What every command shares: consoles, the user-error type, option types."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

console = Console()
console_err = Console(stderr=True)


class UserError(Exception):
    """A problem the user can fix (bad value, bad file); shown as one line, exit code 2."""


SuiteOption = Annotated[
    Path | None,
    typer.Option("--suite", help="Suite TOML file (default: the shipped dclaw10.toml).",
                 dir_okay=False),
]


def load_suite_or_fail(path: Path | None):
    from lrlbench.envs import SuiteError, load_suite

    try:
        return load_suite(path)
    except SuiteError as e:
        raise UserError(str(e)) from None
