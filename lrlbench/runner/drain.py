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
