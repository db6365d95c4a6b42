"""The local executor (the default): a pool of spawned worker processes on this machine, each
claiming job after job from the database."""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rich.console import Console

from lrlbench.db.store import Store
from lrlbench.runner.display import JobsDisplay
from lrlbench.runner.experiment import Protocol
from lrlbench.runner.worker import worker_main

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextmanager
def thread_limits(threads: int) -> Iterator[None]:
    """Environment for the workers spawned meanwhile: OpenMP and BLAS pools as large as the
    job's share of cores (as Ray does for its tasks). torch.set_num_threads alone leaves
    numpy's BLAS a pool per core, and two workers' pools fighting over two cores cost ~9 %
    of training speed (measured: 87 vs 95 steps/s). Values the user set are kept."""
    added = {k: str(threads) for k in THREAD_VARIABLES if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for key in added:
            del os.environ[key]


def run_local(url: str, experiment_id: int, protocol: Protocol, checkpoint_dir: Path,
              workers: int, console: Console, *, threads: int = 1, poll_s: float = 1.0) -> str:
    """Run every unfinished job of the experiment; returns 'done' or 'interrupted'."""
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=worker_main, name=f"lrlbench-worker-{n}",
                         args=(url, experiment_id, protocol, str(checkpoint_dir), threads))
             for n in range(workers)]
    with thread_limits(threads):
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
