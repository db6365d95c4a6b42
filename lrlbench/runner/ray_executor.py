"""The Ray executor: every job is one Ray task, which claims *its own* job through the database.

The database stays the source of truth. A task that finds its job running under another
worker's live lease (the attempt Ray is retrying died mid-job, or an `lrlbench resume` holds it)
waits until the job finishes or the lease runs out, then claims it and resumes from the last
checkpoint; a task that finds it finished returns. So Ray's retries, a second driver and
`lrlbench resume` all converge on one run of each job, and the fencing on `jobs.attempt` refuses
every write of an attempt that lost its lease.

Ctrl-C in the driver (or SIGINT or SIGTERM to it alone, as `timeout`, systemd and batch
schedulers send) cancels the tasks: Ray delivers the cancel as SIGINT to each running task,
which (like a local worker) checkpoints at the next episode boundary and puts its job back to
pending. Ray is imported only here, so the local executor never needs it.
"""

from __future__ import annotations

import signal
import socket
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.console import Console

from lrlbench.db import Fingerprint, JobState, Store, StoreLostError
from lrlbench.runner.display import JobsDisplay
from lrlbench.runner.drain import DeadlineNotice, Drain
from lrlbench.runner.executor import outcome
from lrlbench.runner.experiment import Protocol
from lrlbench.runner.worker import run_claimed, worker_name

MAX_RETRIES = 3  # Ray re-runs a task whose worker process or node died this many times


class RayExecutorError(RuntimeError):
    """The Ray executor cannot run here (Ray missing, or a cluster the database cannot serve)."""


DIED = "died"
"""How a Ray task that failed outside its job (its worker killed, out of memory) settles."""


def run_job_task(url: str, experiment_id: int, job_id: int, protocol: Protocol,
                 checkpoint_dir: str, threads: int, poll_s: float = 1.0,
                 pinned: Fingerprint | None = None, deadline: float | None = None) -> str:
    """Body of one Ray task: claim job `job_id` and run it; returns what became of it
    ('store lost': the database was deleted, replaced or cannot be written; 'not started':
    the task came to a CPU after `deadline`, a `time.time()` value, and left the job pending)."""
    import torch

    torch.set_num_threads(threads)
    stop = threading.Event()
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set()) if in_main else None
    store = Store(url)
    drain = Drain(deadline)
    try:
        while not stop.is_set():
            if drain.due():
                return "not started"
            if pinned is not None:
                store.check_same(pinned)
            job = store.claim_job(experiment_id, worker_name(), protocol.lease_seconds,
                                  job_id=job_id)
            if job is None:
                state = store.job(job_id).state
                if state in (JobState.DONE, JobState.FAILED):
                    return str(state)
                stop.wait(poll_s)  # another worker holds a live lease: wait for it to end
                continue
            outcome = run_claimed(store, url, experiment_id, job, protocol, Path(checkpoint_dir),
                                  stop, pinned)
            if outcome != "lease lost":
                return outcome
        return "interrupted"
    except StoreLostError:
        return "store lost"
    finally:
        store.close()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


class RayCluster:
    """A connection to a Ray cluster (or a new local Ray instance) for one driver session.

    Open it before anything is written, so that a cluster the database cannot serve is
    refused with the database untouched.
    """

    def __init__(self, url: str, address: str | None, num_cpus: int | None) -> None:
        try:
            import ray
        except ImportError:
            raise RayExecutorError("--executor ray needs Ray: pip install 'lrlbench[ray]'"
                                   ) from None
        self.ray = ray
        if address is not None:
            _check_reachable(address)
        try:
            if address is None:
                ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        except ConnectionError as e:
            raise RayExecutorError(f"cannot connect to the Ray cluster at {address!r}: "
                                   f"{str(e).splitlines()[0]}") from None
        try:
            self._check_database(url)
        except RayExecutorError:
            ray.shutdown()
            raise

    def __enter__(self) -> RayCluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.ray.shutdown()  # a local instance stops; a cluster is only disconnected from

    def _check_database(self, url: str) -> None:
        """A SQLite file lives on one machine: refuse it for a cluster of several nodes."""
        nodes = [n for n in self.ray.nodes() if n.get("Alive")]
        if url.startswith("sqlite") and len(nodes) > 1:
            raise RayExecutorError(
                f"the Ray cluster has {len(nodes)} nodes but {url} is an SQLite file that "
                f"only this machine can open; use PostgreSQL (--db postgresql://USER:PASSWORD@"
                f"HOST/DB, see docs/cluster.md)")

    def run(self, url: str, experiment_id: int, protocol: Protocol, checkpoint_dir: Path,
            job_ids: Sequence[int], console: Console, *, cpus_per_job: int = 1,
            poll_s: float = 1.0, pinned: Fingerprint | None = None,
            deadline: float | None = None, methods: Sequence[str] | None = None) -> str:
        """Run the given unfinished jobs as Ray tasks; returns their `outcome` ('store lost'
        when the database is no longer the `pinned` one, or a task could not use it; 'drained'
        when tasks that reached a CPU after `deadline` left their jobs pending); `methods`:
        the outcome is of those methods' jobs only (the caller gave only theirs)."""
        ray = self.ray
        store = Store(url)
        task = ray.remote(run_job_task).options(num_cpus=cpus_per_job, max_retries=MAX_RETRIES)
        refs = {task.remote(url, experiment_id, job_id, protocol, str(checkpoint_dir.resolve()),
                            cpus_per_job, 1.0, pinned, deadline): job_id for job_id in job_ids}
        pending = list(refs)
        # Ctrl-C or SIGTERM sets a flag the loop checks, rather than a KeyboardInterrupt that
        # could land inside Ray's or the database's calls; a second signal acts at once.
        interrupted = threading.Event()

        def on_signal(*_: object) -> None:
            interrupted.set()
            signal.signal(signal.SIGINT, signal.default_int_handler)
            signal.signal(signal.SIGTERM, signal.SIG_DFL)

        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        announce = DeadlineNotice(deadline, console)
        lost = died = False
        try:
            with JobsDisplay(console, protocol) as display:
                while pending and not interrupted.is_set() and not lost:
                    announce.check()
                    done, pending = ray.wait(pending, num_returns=len(pending), timeout=poll_s)
                    for ref in done:
                        settled = _settle(ray, ref, refs[ref], console)
                        lost |= settled == "store lost"
                        died |= settled == DIED
                    try:
                        if pinned is not None:
                            store.check_same(pinned)
                    except StoreLostError as e:
                        console.print(f"[red]error: {e}; cancelling the tasks[/]",
                                      highlight=False, soft_wrap=True)
                        lost = True
                        break
                    display.update(store.jobs(experiment_id))
            if lost:
                for ref in pending:
                    ray.cancel(ref)
                return "store lost"
            if interrupted.is_set():
                console.print("[yellow]interrupted: Ray tasks are checkpointing their jobs…[/]")
                for ref in pending:
                    ray.cancel(ref)
                for ref in pending:
                    _settle(ray, ref, refs[ref], console)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        jobs = store.jobs(experiment_id, methods)
        store.close()
        return outcome(jobs, interrupted=interrupted.is_set(), drained=Drain(deadline).due(),
                       died=died)


def _check_reachable(address: str) -> None:
    """Fail in seconds on a HOST:PORT nobody listens on (ray.init would retry for minutes)."""
    if address == "auto" or "://" in address or ":" not in address:
        return
    host, _, port = address.rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except (OSError, ValueError) as e:
        raise RayExecutorError(f"cannot connect to the Ray cluster at {address!r}: {e} (is "
                               f"`ray start --head` running there?)") from None


def _settle(ray: Any, ref: Any, job_id: int, console: Console) -> str | None:
    """Collect a finished task's outcome; a task that failed outside its job is reported, not
    raised (its job stays claimable, so `lrlbench resume` picks it up), and settles as
    `DIED`."""
    try:
        return ray.get(ref)
    except ray.exceptions.TaskCancelledError:
        return None
    except ray.exceptions.RayError as e:
        console.print(f"[red]Ray task of job {job_id} failed:[/] {str(e).splitlines()[0]}",
                      highlight=False)
        return DIED
