"""The local executor (the default): a pool of spawned worker processes on this machine, each
claiming job after job from the database."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from multiprocessing.process import BaseProcess
from pathlib import Path

from rich.console import Console
from sqlalchemy.exc import DBAPIError

from lrlbench.db import Fingerprint, JobRow, JobState, Store, StoreLostError, one_line
from lrlbench.runner.display import JobsDisplay
from lrlbench.runner.drain import DeadlineNotice, Drain
from lrlbench.runner.experiment import Protocol
from lrlbench.runner.worker import STORE_LOST_EXIT, worker_main

EXIT_CODES = {"done": 0, "failed": 3, "incomplete": 4, "store lost": STORE_LOST_EXIT,
              "drained": 6, "interrupted": 130}
"""`lrlbench run` and `resume` exit with the code of their `outcome` (2: refused before
anything was written or started)."""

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
              workers: int, console: Console, *, threads: int = 1, poll_s: float = 1.0,
              pinned: Fingerprint | None = None, deadline: float | None = None,
              methods: Sequence[str] | None = None) -> str:
    """Run every unfinished job of the experiment (of `methods` only, if given); returns its
    `outcome`, of those jobs.

    A SIGINT or SIGTERM sent to this process alone (as `timeout`, systemd and batch
    schedulers send it, not a terminal's Ctrl-C to the whole group) is passed on to the
    workers, which checkpoint and put their jobs back to pending. A worker that dies is
    reported, and the others go on. A database that is no longer the `pinned` one (deleted,
    replaced) stops the workers: the outcome is 'store lost', as when workers could not use it.
    Past `deadline` (a `time.time()` value), or after a SIGUSR1 to this process, the workers
    claim no new job and the running ones finish: the outcome is 'drained' if jobs are left.
    """
    ctx = mp.get_context("spawn")
    requested = ctx.Event()  # set on SIGUSR1; the workers see it
    drain = Drain(deadline, requested)
    procs = [ctx.Process(target=worker_main, name=f"lrlbench-worker-{n}",
                         args=(url, experiment_id, protocol, str(checkpoint_dir), threads, 2.0,
                               pinned, drain, methods))
             for n in range(workers)]
    stop = threading.Event()

    def forward(signum: int, _frame: object) -> None:
        if not stop.is_set():
            console.print("[yellow]interrupted: workers are checkpointing their jobs…[/]")
        stop.set()
        _signal(procs, signum)

    def request_drain(_signum: int, _frame: object) -> None:
        if not requested.is_set():
            console.print("[yellow]draining (SIGUSR1): running jobs finish, no new job "
                          "starts…[/]")
            requested.set()

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, request_drain)
    store = Store(url)
    announce = DeadlineNotice(deadline, console)
    display = JobsDisplay(console, protocol)
    reported: set[int] = set()
    lost: str | None = None
    try:
        with thread_limits(threads):
            for p in procs:
                p.start()
        with display:
            while lost is None and any(p.is_alive() for p in procs):
                announce.check()
                lost = _poll(store, experiment_id, pinned, display)
                _report_dead(procs, reported, console)
                stop.wait(poll_s)
            lost = lost or _poll(store, experiment_id, pinned, display)
            _report_dead(procs, reported, console)
        if lost is not None:
            console.print(f"[red]error: {lost}; stopping the workers (what they write now "
                          "is lost)[/]", highlight=False, soft_wrap=True)
            _signal(procs, signal.SIGTERM)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for p in procs:
            if p.pid is not None:
                p.join()
    if lost is not None or any(p.exitcode == STORE_LOST_EXIT for p in procs):
        return "store lost"
    try:
        jobs = store.jobs(experiment_id, methods)
    except DBAPIError as e:
        console.print(f"[red]error: {store.display_url} cannot be read "
                      f"({one_line(e.orig)})[/]", highlight=False)
        return "store lost"
    died = any(p.exitcode not in (0, None) for p in procs)
    return outcome(jobs, interrupted=stop.is_set(), drained=drain.due(), died=died)


def _signal(procs: list[BaseProcess], signum: int) -> None:
    for p in procs:
        if p.pid is not None and p.is_alive():
            os.kill(p.pid, signum)


def _poll(store: Store, experiment_id: int, pinned: Fingerprint | None,
          display: JobsDisplay) -> str | None:
    """Show the jobs' progress; returns why the database is lost, if it is. A failed read
    (a locked or briefly unreachable database) only skips this update."""
    try:
        if pinned is not None:
            store.check_same(pinned)
        display.update(store.jobs(experiment_id))
    except StoreLostError as e:
        return str(e)
    except DBAPIError:
        pass
    return None


def outcome(jobs: list[JobRow], *, interrupted: bool, drained: bool = False,
            died: bool = False) -> str:
    """What a run came to: 'interrupted', 'drained' (jobs left unstarted: no new job was to
    start, and every started one finished), 'incomplete' (jobs left unfinished: their workers
    died, `died`, even during a drain), 'failed' (some job failed) or 'done' (every job of the
    grid finished); the executors add 'store lost'. `EXIT_CODES` maps each to the command's
    exit code."""
    states = {j.state for j in jobs}
    if interrupted:
        return "interrupted"
    if states & {JobState.PENDING, JobState.RUNNING}:
        return "drained" if drained and not died else "incomplete"
    return "failed" if JobState.FAILED in states else "done"


def _report_dead(procs: list[BaseProcess], reported: set[int], console: Console) -> None:
    """One line for each worker that ended abnormally (killed, out of memory, crashed)."""
    for n, p in enumerate(procs):
        if n in reported or p.is_alive() or p.exitcode in (0, None):
            continue
        reported.add(n)
        alive = sum(q.is_alive() for q in procs)
        if p.exitcode == STORE_LOST_EXIT:
            console.print(f"[red]worker {n} (pid {p.pid}) stopped: it cannot use the database "
                          f"(its line above says why)[/]; {alive} worker(s) left",
                          highlight=False)
            continue
        how = (f"was killed by signal {-p.exitcode}" if p.exitcode < 0
               else f"exited with code {p.exitcode}")
        console.print(f"[red]worker {n} (pid {p.pid}) {how}[/]; its job goes back to the "
                      f"queue when its lease expires; {alive} worker(s) left", highlight=False)
