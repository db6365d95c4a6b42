"""A worker process: claim a job from the database, run it through the lifelong engine with a
database sink, and repeat until no job is left.

A heartbeat thread renews the job's lease; once the lease has been taken over, every write is
refused by the database (fencing on `attempt`) and the worker abandons the job at the next
episode boundary.
"""

from __future__ import annotations

import os
import resource
import signal
import socket
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy.exc import DBAPIError

from lrlbench.db import (
    ClaimedJob,
    EvalRow,
    Fingerprint,
    JobState,
    Store,
    StoreError,
    StoreLostError,
    TrainRow,
    one_line,
)
from lrlbench.envs import FlatEnv
from lrlbench.runner import checkpoint
from lrlbench.runner.drain import Drain
from lrlbench.runner.drift import DriftRow
from lrlbench.runner.engine import Interrupted, LifelongRun, task_envs
from lrlbench.runner.experiment import Protocol
from lrlbench.runner.loop import TaskProgress

STORE_LOST_EXIT = 5
"""A worker's exit code when the database was deleted, replaced or cannot be written: what it
would write now is lost, so it stops (the run then exits with the same code)."""


class LeaseLost(RuntimeError):
    """Another worker took this job over (our lease expired); stop without writing."""


@dataclass
class Progress:
    """Shared between the training thread and the heartbeat thread."""

    task_index: int = 0
    step: int = 0
    steps_per_s: float = 0.0
    lost: threading.Event = field(default_factory=threading.Event)
    store_lost: str | None = None
    """Why the database cannot be used any more (set with `lost`); None: the lease was lost."""


def checkpoint_path(checkpoint_dir: Path, job: ClaimedJob) -> Path:
    """One file per attempt: a worker that lost its lease may still write its own file, but
    never the one the database points the job's next attempt to."""
    return checkpoint_dir / f"job{job.id}-attempt{job.attempt}.pt"


def job_identity(store: Store, experiment_id: int, protocol: Protocol,
                 job: ClaimedJob) -> checkpoint.Identity:
    """What this job's checkpoints must say they belong to."""
    return checkpoint.Identity(database=store.database_id(),
                               experiment=store.experiment(experiment_id).name, job_id=job.id,
                               protocol_hash=protocol.config_hash(), method=job.method,
                               order=tuple(job.order), seed=job.seed)


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def _heartbeat(url: str, job: ClaimedJob, progress: Progress, lease_s: float,
               stop: threading.Event, pinned: Fingerprint | None) -> None:
    """Renew the lease, and check that the database is still the one the run started in (a
    deleted SQLite file still takes writes through open connections, all of them lost)."""
    store = Store(url)
    try:
        # Often enough for a live progress display, and well inside the lease.
        while not stop.wait(min(max(lease_s / 4, 0.2), 5.0)):
            try:
                if pinned is not None:
                    store.check_same(pinned)
                alive = store.heartbeat(job.id, job.attempt, task_index=progress.task_index,
                                        step=progress.step, steps_per_s=progress.steps_per_s,
                                        lease_seconds=lease_s)
            except StoreLostError as e:
                progress.store_lost = str(e)
                alive = False
            except DBAPIError:
                continue  # the training thread's own writes fail too if this lasts
            if not alive:
                progress.lost.set()
                return
    finally:
        store.close()  # one connection per job would pile up on a server over days


class DatabaseSink:
    """The engine's output for a claimed job: rows and checkpoints into the results database,
    every write fenced on the job's attempt, progress shared with the heartbeat thread."""

    def __init__(self, store: Store, job: ClaimedJob, identity: checkpoint.Identity,
                 checkpoint_file: Path, progress: Progress) -> None:
        self.store, self.job, self.identity, self.checkpoint_file, self.progress = (
            store, job, identity, checkpoint_file, progress)
        self._started, self._steps_at_start = time.perf_counter(), progress.step
        # (task index, step) where the job resumes: this attempt's start, then its last checkpoint
        self._saved = (progress.task_index, progress.step)

    def _fenced(self, ok: bool) -> None:
        if not ok:
            raise LeaseLost(f"job {self.job.id} was taken over by another worker")

    def start(self, global_step: int | None) -> None:
        """Before the run's first write: discard what earlier attempts stored past this
        attempt's starting point (`global_step` of its checkpoint; None: from scratch), which
        it computes again, perhaps on another machine."""
        self._fenced(self.store.start_attempt(self.job.id, self.job.attempt, global_step))

    def write_evaluations(self, rows: Sequence[EvalRow]) -> None:
        self._fenced(self.store.write_evaluations(self.job.id, self.job.attempt, rows))

    def write_train_log(self, rows: Sequence[TrainRow]) -> None:
        self._fenced(self.store.write_train_log(self.job.id, self.job.attempt, rows))

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        checkpoint.save(self.checkpoint_file, state, self.identity, self.job.attempt)
        self._fenced(self.store.set_checkpoint(self.job.id, self.job.attempt,
                                               str(self.checkpoint_file)))
        # After a task's last checkpoint the next task is K for the last one: show task K−1.
        self._saved = (min(state["task_index"], len(self.job.order) - 1),
                       state["agent"]["env_steps"])
        previous = self.job.checkpoint
        if previous and Path(previous) != self.checkpoint_file \
                and Path(previous).parent == self.checkpoint_file.parent:
            Path(previous).unlink(missing_ok=True)  # the attempt resumed from it; now superseded

    def on_episode(self, task_index: int, progress: TaskProgress, global_step: int) -> None:
        if self.progress.lost.is_set():
            if self.progress.store_lost is not None:
                raise StoreLostError(self.progress.store_lost)
            raise LeaseLost(f"job {self.job.id} lost its lease")
        elapsed = time.perf_counter() - self._started
        self.progress.task_index, self.progress.step = task_index, global_step
        self.progress.steps_per_s = (global_step - self._steps_at_start) / max(elapsed, 1e-9)

    def park(self, lease_seconds: float) -> None:
        """On an interruption, with the heartbeat stopped: record where the job resumes (the
        last checkpoint, or the attempt's start if it saved none), not the last heartbeat's
        position, which is up to one interval old."""
        self._record_position(*self._saved, lease_seconds)

    def _record_position(self, task_index: int, step: int, lease_seconds: float) -> None:
        self._fenced(self.store.heartbeat(
            self.job.id, self.job.attempt, task_index=task_index, step=step,
            steps_per_s=self.progress.steps_per_s, lease_seconds=lease_seconds))

    def write_drift(self, rows: Sequence[DriftRow]) -> None:
        self._fenced(self.store.write_drift(self.job.id, self.job.attempt, rows))

    def finish(self, global_step: int, lease_seconds: float, rows: int, method_bytes: int
               ) -> None:
        """Last heartbeat with the final position, then mark the job done (`rows`: its p
        matrix's rows, which the database checks are all stored)."""
        self._record_position(len(self.job.order) - 1, global_step, lease_seconds)
        self._fenced(self.store.finish_job(self.job.id, self.job.attempt, rows=rows,
                                           method_bytes=method_bytes))


def peak_rss_bytes() -> int:
    """This process's peak resident memory so far (a worker's, over the jobs it ran)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB


def resume_state(job: ClaimedJob, identity: checkpoint.Identity) -> dict[str, Any] | None:
    """The state to resume from: the job's last checkpoint, if it is whole and its own.

    A checkpoint of another job (a file copied between jobs, or another database sharing the
    checkpoint folder) is refused with one line on stderr and the job restarts from scratch,
    its earlier rows discarded (`DatabaseSink.start`), so the stored results are this job's
    own. A damaged file fails the job, which keeps what it has stored (`resume` names the file
    to delete)."""
    if not job.checkpoint or not Path(job.checkpoint).exists():
        return None
    try:
        return checkpoint.load(Path(job.checkpoint), identity, job.attempt)
    except checkpoint.ForeignCheckpointError as e:
        print(f"lrlbench: {e}; job {job.id} restarts from scratch", file=sys.stderr)
        return None


def run_job(store: Store, url: str, job: ClaimedJob, protocol: Protocol, checkpoint_dir: Path,
            stop_requested: threading.Event, identity: checkpoint.Identity,
            pinned: Fingerprint | None = None) -> None:
    """Train one claimed job to the end (or until interrupted / taken over)."""
    from lrlbench.sac.agent import SACAgent

    tasks = task_envs(job.order, protocol.suite, job.seed)
    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, len(tasks), protocol.sac,
                     seed=job.seed, method=protocol.build_method(job.method))
    state = resume_state(job, identity)
    start_step = state["agent"]["env_steps"] if state else 0  # where this attempt takes over
    progress = Progress(task_index=state["task_index"] if state else 0, step=start_step)
    stop_heartbeat = threading.Event()
    beat = threading.Thread(target=_heartbeat, daemon=True,
                            args=(url, job, progress, protocol.lease_seconds, stop_heartbeat,
                                  pinned))
    beat.start()
    sink = DatabaseSink(store, job, identity, checkpoint_path(checkpoint_dir, job), progress)
    try:
        sink.start(start_step if state else None)
        run = LifelongRun(agent, tasks, protocol.schedule(), sink, stop_requested,
                          joint=agent.method.layout == "joint")
        started = time.perf_counter()

        def record_cost() -> None:  # on the attempt's own row, done or interrupted
            # The steps this attempt took: the agent's count is restored from the checkpoint
            # inside `run.run`, so it is measured from `start_step`, not from its value here.
            store.end_attempt(job.id, job.attempt, wall_s=time.perf_counter() - started,
                              env_steps=agent.env_steps - start_step,
                              peak_rss_bytes=peak_rss_bytes())

        try:
            run.run(state)
        except Interrupted:
            record_cost()
            stop_heartbeat.set()
            # A heartbeat in flight must not overwrite what park writes; the wait is bounded so
            # that a database that stopped answering cannot hang the stop.
            beat.join(timeout=10)
            sink.park(protocol.lease_seconds)
            raise
        record_cost()
        sink.finish(agent.env_steps, protocol.lease_seconds, rows=len(run.phases),
                    method_bytes=sum(agent.method.memory_bytes().values()))
    finally:
        stop_heartbeat.set()


def run_claimed(store: Store, url: str, experiment_id: int, job: ClaimedJob, protocol: Protocol,
                checkpoint_dir: Path, stop: threading.Event,
                pinned: Fingerprint | None = None) -> str:
    """Run a claimed job and settle it in the database; returns what became of it:
    'done', 'failed' (the error and traceback are stored), 'interrupted' (checkpointed, back
    to pending) or 'lease lost' (another worker owns it now; nothing more was written).
    Raises StoreLostError when the database is gone, replaced or cannot record the outcome."""
    try:
        try:
            run_job(store, url, job, protocol, checkpoint_dir, stop,
                    job_identity(store, experiment_id, protocol, job), pinned)
        except Interrupted:
            store.release_job(job.id, job.attempt)
            return "interrupted"
        except LeaseLost:
            return "lease lost"
        except StoreLostError:
            raise
        except Exception as e:
            store.finish_job(job.id, job.attempt,
                             error=f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
            return "failed"
    except DBAPIError as e:
        raise StoreLostError(f"{store.display_url} cannot be written "
                             f"({one_line(e.orig)})") from None
    return "done"


def worker_main(url: str, experiment_id: int, protocol: Protocol, checkpoint_dir: str,
                threads: int = 1, poll_s: float = 2.0, pinned: Fingerprint | None = None,
                drain: Drain | None = None, methods: Sequence[str] | None = None) -> None:
    """Process entry point: claim and run jobs (of `methods` only, if given) until none is
    pending or running elsewhere, or until `drain` is due (the job it runs then finishes).
    A database that is lost or unusable (`StoreLostError`) ends the process with one line on
    stderr and exit code `STORE_LOST_EXIT`."""
    import torch

    torch.set_num_threads(threads)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        _work(url, experiment_id, protocol, Path(checkpoint_dir), stop, poll_s, pinned,
              drain or Drain(), methods)
    except (StoreError, DBAPIError) as e:
        reason = one_line(e.orig) if isinstance(e, DBAPIError) else str(e)
        print(f"lrlbench worker {os.getpid()}: {reason}; stopping", file=sys.stderr)
        sys.exit(STORE_LOST_EXIT)


def _work(url: str, experiment_id: int, protocol: Protocol, checkpoint_dir: Path,
          stop: threading.Event, poll_s: float, pinned: Fingerprint | None, drain: Drain,
          methods: Sequence[str] | None) -> None:
    store = Store(url)
    name = worker_name()
    while not stop.is_set() and not drain.due():
        if pinned is not None:
            store.check_same(pinned)
        job = store.claim_job(experiment_id, name, protocol.lease_seconds, methods=methods)
        if job is None:
            states = {j.state for j in store.jobs(experiment_id, methods)}
            if states & {JobState.PENDING, JobState.RUNNING}:  # a lease may still expire
                stop.wait(poll_s)
                continue
            return
        outcome = run_claimed(store, url, experiment_id, job, protocol, checkpoint_dir, stop,
                              pinned)
        if outcome == "interrupted":
            return
