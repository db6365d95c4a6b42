"""A worker process: claim a job from the database, run it through the lifelong engine with a
database sink, and repeat until no job is left.

A heartbeat thread renews the job's lease; once the lease has been taken over, every write is
refused by the database (fencing on `attempt`) and the worker abandons the job at the next
episode boundary.
"""

from __future__ import annotations

import os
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

from lrlbench.db import ClaimedJob, EvalRow, JobState, Store, TrainRow
from lrlbench.envs import FlatEnv
from lrlbench.runner import checkpoint
from lrlbench.runner.engine import Interrupted, LifelongRun, task_envs
from lrlbench.runner.experiment import Protocol
from lrlbench.runner.loop import TaskProgress


class LeaseLost(RuntimeError):
    """Another worker took this job over (our lease expired); stop without writing."""


@dataclass
class Progress:
    """Shared between the training thread and the heartbeat thread."""

    task_index: int = 0
    step: int = 0
    steps_per_s: float = 0.0
    lost: threading.Event = field(default_factory=threading.Event)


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
               stop: threading.Event) -> None:
    store = Store(url)
    try:
        # Often enough for a live progress display, and well inside the lease.
        while not stop.wait(min(max(lease_s / 4, 0.2), 5.0)):
            alive = store.heartbeat(job.id, job.attempt, task_index=progress.task_index,
                                    step=progress.step, steps_per_s=progress.steps_per_s,
                                    lease_seconds=lease_s)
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

    def _fenced(self, ok: bool) -> None:
        if not ok:
            raise LeaseLost(f"job {self.job.id} was taken over by another worker")

    def write_evaluations(self, rows: Sequence[EvalRow]) -> None:
        self._fenced(self.store.write_evaluations(self.job.id, self.job.attempt, rows))

    def write_train_log(self, rows: Sequence[TrainRow]) -> None:
        self._fenced(self.store.write_train_log(self.job.id, self.job.attempt, rows))

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        checkpoint.save(self.checkpoint_file, state, self.identity, self.job.attempt)
        self._fenced(self.store.set_checkpoint(self.job.id, self.job.attempt,
                                               str(self.checkpoint_file)))
        previous = self.job.checkpoint
        if previous and Path(previous) != self.checkpoint_file:
            Path(previous).unlink(missing_ok=True)  # the attempt resumed from it; now superseded

    def on_episode(self, task_index: int, progress: TaskProgress, global_step: int) -> None:
        if self.progress.lost.is_set():
            raise LeaseLost(f"job {self.job.id} lost its lease")
        elapsed = time.perf_counter() - self._started
        self.progress.task_index, self.progress.step = task_index, global_step
        self.progress.steps_per_s = (global_step - self._steps_at_start) / max(elapsed, 1e-9)

    def finish(self, global_step: int, lease_seconds: float) -> None:
        """Last heartbeat with the final position, then mark the job done."""
        self._fenced(self.store.heartbeat(
            self.job.id, self.job.attempt, task_index=len(self.job.order) - 1,
            step=global_step, steps_per_s=self.progress.steps_per_s,
            lease_seconds=lease_seconds))
        self._fenced(self.store.finish_job(self.job.id, self.job.attempt))


def resume_state(job: ClaimedJob, identity: checkpoint.Identity) -> dict[str, Any] | None:
    """The state to resume from: the job's last checkpoint, if it is whole and its own.

    A checkpoint of another job (a file copied between jobs, or another database sharing the
    checkpoint folder) is refused with one line on stderr and the job restarts from scratch:
    every row it writes again is the same (same seed) and replayed writes are idempotent, so
    the stored results end up exactly those of this job. A damaged file fails the job, which
    keeps what it has stored (`resume` names the file to delete)."""
    if not job.checkpoint or not Path(job.checkpoint).exists():
        return None
    try:
        return checkpoint.load(Path(job.checkpoint), identity, job.attempt)
    except checkpoint.ForeignCheckpointError as e:
        print(f"lrlbench: {e}; job {job.id} restarts from scratch", file=sys.stderr)
        return None


def run_job(store: Store, url: str, job: ClaimedJob, protocol: Protocol, checkpoint_dir: Path,
            stop_requested: threading.Event, identity: checkpoint.Identity) -> None:
    """Train one claimed job to the end (or until interrupted / taken over)."""
    from lrlbench.sac.agent import SACAgent

    tasks = task_envs(job.order, protocol.suite, job.seed)
    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, len(tasks), protocol.sac,
                     seed=job.seed, method=protocol.build_method(job.method))
    state = resume_state(job, identity)
    progress = Progress(task_index=state["task_index"] if state else 0,
                        step=state["agent"]["env_steps"] if state else 0)
    stop_heartbeat = threading.Event()
    beat = threading.Thread(target=_heartbeat, daemon=True,
                            args=(url, job, progress, protocol.lease_seconds, stop_heartbeat))
    beat.start()
    sink = DatabaseSink(store, job, identity, checkpoint_path(checkpoint_dir, job), progress)
    try:
        LifelongRun(agent, tasks, protocol.schedule(), sink, stop_requested,
                    joint=agent.method.layout == "joint").run(state)
        sink.finish(agent.env_steps, protocol.lease_seconds)
    finally:
        stop_heartbeat.set()


def run_claimed(store: Store, url: str, experiment_id: int, job: ClaimedJob, protocol: Protocol,
                checkpoint_dir: Path, stop: threading.Event) -> str:
    """Run a claimed job and settle it in the database; returns what became of it:
    'done', 'failed' (the error and traceback are stored), 'interrupted' (checkpointed, back
    to pending) or 'lease lost' (another worker owns it now; nothing more was written)."""
    try:
        run_job(store, url, job, protocol, checkpoint_dir, stop,
                job_identity(store, experiment_id, protocol, job))
    except Interrupted:
        store.release_job(job.id, job.attempt)
        return "interrupted"
    except LeaseLost:
        return "lease lost"
    except Exception as e:
        store.finish_job(job.id, job.attempt,
                         error=f"{type(e).__name__}: {e}\n{traceback.format_exc()}")
        return "failed"
    return "done"


def worker_main(url: str, experiment_id: int, protocol: Protocol, checkpoint_dir: str,
                threads: int = 1, poll_s: float = 2.0) -> None:
    """Process entry point: claim and run jobs until none is pending or running elsewhere."""
    import torch

    torch.set_num_threads(threads)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    store = Store(url)
    name = worker_name()
    while not stop.is_set():
        job = store.claim_job(experiment_id, name, protocol.lease_seconds)
        if job is None:
            states = {j.state for j in store.jobs(experiment_id)}
            if states & {JobState.PENDING, JobState.RUNNING}:  # a lease may still expire
                stop.wait(poll_s)
                continue
            return
        outcome = run_claimed(store, url, experiment_id, job, protocol, Path(checkpoint_dir), stop)
        if outcome == "interrupted":
            return
