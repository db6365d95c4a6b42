"""A worker process: claim a job from the database, train it task by task, write every
evaluation, checkpoint, and repeat until no job is left.

Exactness on resume: checkpoints are taken only at episode boundaries (the training loop
resets lazily), evaluations reseed their environments and use the deterministic policy, so
they never touch the training RNG streams. A heartbeat thread renews the job's lease; once the
lease has been taken over, every write is refused by the database (fencing on `attempt`) and
the worker abandons the job at the next episode boundary.
"""

from __future__ import annotations

import math
import os
import signal
import socket
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from lrlbench.db.store import ClaimedJob, EvalRow, Store, TrainRow
from lrlbench.runner import checkpoint
from lrlbench.runner.experiment import Protocol
from lrlbench.runner.loop import TaskProgress, evaluate_task, train_task
from lrlbench.runner.sequence import env_seed, make_envs


class LeaseLost(RuntimeError):
    """Another worker took this job over (our lease expired); stop without writing."""


class Interrupted(RuntimeError):
    """Ctrl-C: the job was checkpointed and goes back to pending."""


@dataclass
class Progress:
    """Shared between the training thread and the heartbeat thread."""

    task_index: int = 0
    step: int = 0
    steps_per_s: float = 0.0
    lost: threading.Event = field(default_factory=threading.Event)


def checkpoint_path(checkpoint_dir: Path, job: ClaimedJob) -> Path:
    return checkpoint_dir / f"job{job.id}.pt"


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


def run_job(store: Store, url: str, job: ClaimedJob, protocol: Protocol, checkpoint_dir: Path,
            stop_requested: threading.Event) -> None:
    """Train one claimed job to the end (or until interrupted / taken over)."""
    from lrlbench.sac.agent import SACAgent

    suite, cfg = protocol.suite, protocol.sac
    method = protocol.build_method(job.method)
    order = tuple(job.order)
    k = len(order)
    train_envs, eval_envs = make_envs(order, suite, job.seed)
    agent = SACAgent(train_envs[0].observation_dim, train_envs[0].action_dim, k, cfg,
                     seed=job.seed, method=method)
    ckpt = checkpoint_path(checkpoint_dir, job)
    task_index, start_step = 0, 0
    if job.checkpoint and Path(job.checkpoint).exists():
        state = checkpoint.load(Path(job.checkpoint))
        agent.load_state_dict(state["agent"])
        for env, env_state in zip(train_envs, state["envs"], strict=True):
            env.set_state(env_state)
        task_index, start_step = state["task_index"], state["step"]

    progress = Progress(task_index=task_index, step=agent.env_steps)
    stop_heartbeat = threading.Event()
    beat = threading.Thread(target=_heartbeat, daemon=True,
                            args=(url, job, progress, protocol.lease_seconds, stop_heartbeat))
    beat.start()
    pending_log: list[TrainRow] = []
    t_start, steps_at_start = time.perf_counter(), agent.env_steps

    def fenced(ok: bool) -> None:
        if not ok:
            raise LeaseLost(f"job {job.id} was taken over by another worker")

    def evaluate_all(kind: str, trained: int) -> None:
        rows = []
        for j, env in enumerate(eval_envs):
            res = evaluate_task(agent, env, j, protocol.n_eval_episodes,
                                env_seed(job.seed, j, True))
            rows.append(EvalRow(kind=kind, trained_task_index=trained, eval_task_index=j,
                                eval_task_id=order[j], global_step=agent.env_steps,
                                mean_return=res.mean_return, std_return=res.std_return,
                                success_rate=res.success_rate, n_episodes=res.n_episodes))
        fenced(store.write_evaluations(job.id, job.attempt, rows))

    def save_checkpoint(i: int, step: int) -> None:
        checkpoint.save(ckpt, {"agent": agent.state_dict(), "task_index": i, "step": step,
                               "envs": [env.get_state() for env in train_envs]})
        fenced(store.set_checkpoint(job.id, job.attempt, str(ckpt)))

    def flush_log() -> None:
        if pending_log:
            fenced(store.write_train_log(job.id, job.attempt, pending_log))
            pending_log.clear()

    def at_episode_end(i: int, p: TaskProgress) -> None:
        if progress.lost.is_set():
            raise LeaseLost(f"job {job.id} lost its lease")
        elapsed = time.perf_counter() - t_start
        progress.task_index, progress.step = i, agent.env_steps
        progress.steps_per_s = (agent.env_steps - steps_at_start) / max(elapsed, 1e-9)
        losses = p.losses or {}
        if losses and not all(math.isfinite(v) for v in losses.values()):
            bad = {k: v for k, v in losses.items() if not math.isfinite(v)}
            raise FloatingPointError(f"non-finite loss at task {i}, step {p.step}: {bad}")
        pending_log.append(TrainRow(global_step=agent.env_steps, task_index=i,
                                    metrics={"episode_return": p.episode_return, **losses}))
        if p.step % protocol.eval_every == 0 and p.step < p.steps:
            evaluate_all("periodic", i)
        due = p.step % protocol.checkpoint_every == 0 and p.step < p.steps
        if due or stop_requested.is_set():
            flush_log()
            save_checkpoint(i, p.step)
        if stop_requested.is_set():
            raise Interrupted

    try:
        if task_index == 0 and start_step == 0:
            evaluate_all("initial", -1)
        for i in range(task_index, k):
            if method.trains:
                train_task(agent, train_envs[i], i, cfg.steps_per_task,
                           start_step=start_step if i == task_index else 0,
                           every=suite.timing.episode_steps,
                           on_every=lambda p, i=i: at_episode_end(i, p))
            flush_log()
            evaluate_all("final", i)
            save_checkpoint(i + 1, 0)
            if stop_requested.is_set() and i + 1 < k:
                raise Interrupted
        fenced(store.heartbeat(job.id, job.attempt, task_index=k - 1, step=agent.env_steps,
                               steps_per_s=progress.steps_per_s,
                               lease_seconds=protocol.lease_seconds))
        fenced(store.finish_job(job.id, job.attempt))
    finally:
        stop_heartbeat.set()


def run_claimed(store: Store, url: str, job: ClaimedJob, protocol: Protocol,
                checkpoint_dir: Path, stop: threading.Event) -> str:
    """Run a claimed job and settle it in the database; returns what became of it:
    'done', 'failed' (the error and traceback are stored), 'interrupted' (checkpointed, back
    to pending) or 'lease lost' (another worker owns it now; nothing more was written)."""
    try:
        run_job(store, url, job, protocol, checkpoint_dir, stop)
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
            if "pending" in states or "running" in states:  # a lease may still expire
                stop.wait(poll_s)
                continue
            return
        if run_claimed(store, url, job, protocol, Path(checkpoint_dir), stop) == "interrupted":
            return
