"""Draining a run: no new job is claimed, the running ones finish.

A job stopped half-way resumes only from a checkpoint that survives, and on a batch allocation
or a borrowed machine it often does not. So `--no-new-jobs-after DURATION` (or SIGUSR1 to the
local driver) ends a run at a job boundary: the allocation's last hour finishes jobs instead of
starting ones it would throw away.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from multiprocessing.synchronize import Event

from rich.console import Console


@dataclass(frozen=True)
class Drain:
    """When a worker stops claiming jobs: past `deadline` (a `time.time()` value; None: never)
    or once `requested` is set (the local driver's SIGUSR1; an Event of the spawn context, so
    it crosses into the worker processes)."""

    deadline: float | None = None
    requested: Event | None = None

    def due(self) -> bool:
        if self.requested is not None and self.requested.is_set():
            return True
        return self.deadline is not None and time.time() >= self.deadline


class DeadlineNotice:
    """The driver's one line on the console when `--no-new-jobs-after` comes due."""

    def __init__(self, deadline: float | None, console: Console) -> None:
        self.deadline, self.console, self.said = deadline, console, False

    def check(self) -> None:
        if self.deadline is not None and not self.said and time.time() >= self.deadline:
            self.said = True
            self.console.print("[yellow]--no-new-jobs-after is due: running jobs finish, no "
                               "new job starts[/]")
