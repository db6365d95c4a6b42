"""Live progress of an experiment's jobs, read from the database (the single source of truth),
whichever executor runs them."""

from __future__ import annotations

import os
import socket
from datetime import datetime

from rich.console import Console
from rich.progress import (
    BarColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeRemainingColumn,
)

from lrlbench.db import JobRow, JobState
from lrlbench.runner.experiment import Protocol


class JobsDisplay:
    """One bar per running job and one overall; plain lines when stdout is not a terminal."""

    def __init__(self, console: Console, protocol: Protocol) -> None:
        self.console, self.protocol = console, protocol
        self.live = console.is_terminal
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                 TextColumn("{task.fields[info]}"), TimeRemainingColumn(),
                                 console=console, disable=not self.live)
        self.overall: TaskID | None = None
        self.bars: dict[int, TaskID] = {}
        self.last_state: dict[int, str] = {}

    def __enter__(self) -> JobsDisplay:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)

    def update(self, jobs: list[JobRow]) -> None:
        steps = self.protocol.steps_per_task
        done = sum(j.state in (JobState.DONE, JobState.FAILED) for j in jobs)
        if self.overall is None:
            self.overall = self.progress.add_task("all jobs", total=len(jobs), info="")
        failed = sum(j.state == JobState.FAILED for j in jobs)
        self.progress.update(self.overall, completed=done,
                             info=f"{done}/{len(jobs)} finished, {failed} failed")
        for j in jobs:
            total = steps * len(j.order)
            if j.state == JobState.RUNNING:
                info = (f"task {min(j.task_index + 1, len(j.order))}/{len(j.order)} "
                        f"{j.steps_per_s or 0:5.0f} steps/s")
                if j.id not in self.bars:
                    self.bars[j.id] = self.progress.add_task(
                        f"#{j.id} {j.method} {j.order_id} seed {j.seed}", total=total, info=info)
                self.progress.update(self.bars[j.id], completed=j.step or 0, info=info)
            elif j.id in self.bars:
                self.progress.remove_task(self.bars.pop(j.id))
            if not self.live and self.last_state.get(j.id) != j.state:
                has_error = j.state == JobState.FAILED and j.error
                extra = f": {j.error.splitlines()[0]}" if has_error else ""
                self.console.print(f"job {j.id} ({j.method}, {j.order_id}, seed {j.seed}) "
                                   f"{j.state}{extra}", highlight=False)
            self.last_state[j.id] = j.state


def worker_liveness(job: JobRow, now: datetime) -> str:
    """What is known of a running job's worker: its lease ran out (the worker died or hangs),
    or it ran on this host and its process is gone."""
    if job.state != JobState.RUNNING:
        return ""
    if job.lease_expires_at is not None and job.lease_expires_at < now:
        late = (now - job.lease_expires_at).total_seconds()
        return f"lease expired {late:.0f} s ago: worker dead or hung; resume takes it over"
    host, _, pid = (job.worker or "").rpartition(":")
    if host == socket.gethostname() and pid.isdigit() and not _alive(int(pid)):
        return f"worker pid {pid} is gone; resume takes the job over when its lease ends"
    return ""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True
