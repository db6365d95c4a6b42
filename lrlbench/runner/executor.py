"""The local executor (the default): a pool of spawned worker processes on this machine, each
claiming job after job from the database."""

from __future__ import annotations

import multiprocessing as mp
import time
from pathlib import Path

from rich.console import Console

from lrlbench.db.store import Store
from lrlbench.runner.display import JobsDisplay
from lrlbench.runner.experiment import Protocol
from lrlbench.runner.worker import worker_main


def run_local(url: str, experiment_id: int, protocol: Protocol, checkpoint_dir: Path,
              workers: int, console: Console, *, threads: int = 1, poll_s: float = 1.0) -> str:
    """Run every unfinished job of the experiment; returns 'done' or 'interrupted'."""
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=worker_main, name=f"lrlbench-worker-{n}",
                         args=(url, experiment_id, protocol, str(checkpoint_dir), threads))
             for n in range(workers)]
    for p in procs:
        p.start()
    store = Store(url)
    display = JobsDisplay(console, protocol)
    interrupted = False
    try:
        with display:
            while any(p.is_alive() for p in procs):
                display.update(store.jobs(experiment_id))
                time.sleep(poll_s)
            display.update(store.jobs(experiment_id))
    except KeyboardInterrupt:
        interrupted = True
        console.print("[yellow]interrupted: workers are checkpointing their jobs…[/]")
    for p in procs:
        p.join()
    states = {j.state for j in store.jobs(experiment_id)}
    return "interrupted" if interrupted or "pending" in states else "done"
