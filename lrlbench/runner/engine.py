"""The lifelong-run engine: train an agent on the tasks of an order, one after another, and
evaluate every task after each (the p[i, j] matrix) and every `eval_every` steps.

One engine drives every run: a database job (`runner.worker`, local pool or Ray), `lrlbench
train` (one task) and the tests. What happens to its output is the sink's business
(`DatabaseSink` in the worker, `MemorySink` here), so tests exercise the production loop,
checkpoints and periodic evaluations included.

Exactness on resume: checkpoints are taken only at episode boundaries (the training loop resets
lazily), and evaluations reseed their environments and use the deterministic policy, so they
never touch the training RNG streams. Task indices inside the agent are positions in the order,
so head i belongs to order[i].
"""

from __future__ import annotations

import io
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from lrlbench.db import EvalRow, TrainRow
from lrlbench.envs import FlatEnv, Suite, load_flat
from lrlbench.runner import drift
from lrlbench.runner.drift import DriftRow
from lrlbench.runner.loop import TaskProgress, evaluate_task, train_tasks
from lrlbench.sac.agent import SACAgent, to_device

TRAIN_SEED_OFFSET, EVAL_SEED_OFFSET = 0, 500


STOP_GRACE_S = 10.0
"""How long a stop waits for the episode to end (and a checkpoint to be taken there) before
the run stops where it is and resumes later from its last checkpoint."""


class Interrupted(RuntimeError):
    """A stop was requested; the run checkpointed at an episode's end, or (an episode that did
    not end within `STOP_GRACE_S`) stopped mid-episode and resumes from its last checkpoint."""


@dataclass(frozen=True)
class Schedule:
    """How long each task trains and when the engine evaluates and checkpoints."""

    steps_per_task: int
    eval_every: int
    """Steps between periodic evaluations of every task (0: none)."""
    n_eval_episodes: int
    checkpoint_every: int
    """Steps between mid-task checkpoints (0: only at task ends); a multiple of the episode."""
    episode_steps: int
    n_final_episodes: int | None = None
    """Episodes of the initial and end-of-task evaluations (the p[i, j] every metric is made
    of), when they need more than the periodic ones; None: n_eval_episodes."""

    def episodes(self, kind: str) -> int:
        """Evaluation episodes of an evaluation of `kind` ("initial", "periodic", "final")."""
        if kind == "periodic" or self.n_final_episodes is None:
            return self.n_eval_episodes
        return self.n_final_episodes


@dataclass(frozen=True)
class TaskEnv:
    """One task of the order: its training environment and its seeded evaluation environment."""

    task_id: str
    train: FlatEnv
    evaluation: FlatEnv
    eval_seed: int


class Sink(Protocol):
    """Where a run's output goes. Each call may raise to abandon the run (e.g. a lost lease)."""

    def write_evaluations(self, rows: Sequence[EvalRow]) -> None: ...

    def write_train_log(self, rows: Sequence[TrainRow]) -> None: ...

    def save_checkpoint(self, state: dict[str, Any]) -> None: ...

    def write_drift(self, rows: Sequence[DriftRow]) -> None:
        """At the end of a lifelong run: each past task's policy drift."""

    def on_episode(self, task_index: int, progress: TaskProgress, global_step: int) -> None:
        """After every training episode (progress display, heartbeat, lease checks)."""


@dataclass
class MemorySink:
    """Keeps everything in memory, for the tests and for library users who want a run's rows
    without a database (`lrlbench train` writes CSV through its own sink)."""

    evaluations: list[EvalRow] = field(default_factory=list)
    train_log: list[TrainRow] = field(default_factory=list)
    drift: list[DriftRow] = field(default_factory=list)
    checkpoints: list[bytes] = field(default_factory=list)
    """Each checkpoint serialised as `torch.save` wrote it (a copy, not live tensors)."""

    def write_evaluations(self, rows: Sequence[EvalRow]) -> None:
        self.evaluations.extend(rows)

    def write_train_log(self, rows: Sequence[TrainRow]) -> None:
        self.train_log.extend(rows)

    def write_drift(self, rows: Sequence[DriftRow]) -> None:
        self.drift.extend(rows)

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        buffer = io.BytesIO()
        torch.save(state, buffer)
        self.checkpoints.append(buffer.getvalue())

    def on_episode(self, task_index: int, progress: TaskProgress, global_step: int) -> None:
        pass

    def checkpoint(self, n: int = -1) -> dict[str, Any]:
        """The n-th checkpoint taken, loaded as a worker would load it."""
        return torch.load(io.BytesIO(self.checkpoints[n]), weights_only=True)

    def p_matrix(self) -> np.ndarray:
        """p[i, j]: the final return on task j after training phase i (task i of a lifelong
        run; a joint job has one row), NaN where missing."""
        finals = [r for r in self.evaluations if r.kind == "final"]
        shape = (1 + max(r.trained_task_index for r in finals),
                 1 + max(r.eval_task_index for r in finals))
        p = np.full(shape, np.nan)
        for r in finals:
            p[r.trained_task_index, r.eval_task_index] = r.mean_return
        return p


def env_seed(seed: int, position: int, evaluation: bool) -> int:
    """Environment seed of the task at `position`: separate streams for training and evaluation."""
    return seed * 1000 + (EVAL_SEED_OFFSET if evaluation else TRAIN_SEED_OFFSET) + position


def task_envs(order: Sequence[str], suite: Suite, seed: int) -> list[TaskEnv]:
    """Training and evaluation environments for every task of `order`, seeded by position."""
    return [TaskEnv(t, load_flat(t, seed=env_seed(seed, k, False), suite=suite),
                    load_flat(t, seed=env_seed(seed, k, True), suite=suite),
                    env_seed(seed, k, True))
            for k, t in enumerate(order)]


class LifelongRun:
    """One agent trained on `tasks` in order, with `schedule`, reporting to `sink`."""

    def __init__(self, agent: SACAgent, tasks: Sequence[TaskEnv], schedule: Schedule,
                 sink: Sink, stop: threading.Event | None = None, *, joint: bool = False
                 ) -> None:
        self.agent, self.tasks, self.schedule, self.sink = agent, list(tasks), schedule, sink
        # Phases: the tasks trained together. A lifelong run has one phase per task; a joint
        # (multi-task) job one phase of all K tasks for K * steps_per_task steps, whose final
        # evaluation is the single row of its p matrix.
        k = len(self.tasks)
        self.phases = [list(range(k))] if joint else [[i] for i in range(k)]
        self.stop = stop if stop is not None else threading.Event()
        self._log: list[TrainRow] = []
        self._stop_seen: float | None = None
        self._kept: list[dict[str, Any]] = []  # drift snapshots of the tasks trained so far

    def run(self, checkpoint: dict[str, Any] | None = None) -> None:
        """Train every task from the start, or from `checkpoint` (a state `save_checkpoint`
        received); raises `Interrupted` after checkpointing when `stop` is set."""
        task_index, start_step = 0, 0
        if checkpoint is not None:
            task_index, start_step = self._restore(checkpoint)
        if task_index == 0 and start_step == 0:
            self.evaluate_all("initial", -1)
        s = self.schedule
        every = math.gcd(s.eval_every or s.episode_steps, s.episode_steps)
        for i in range(task_index, len(self.phases)):
            phase = self.phases[i]
            if self.agent.method.trains:
                train_tasks(self.agent, [self.tasks[t].train for t in phase], phase,
                            s.steps_per_task * len(phase),
                            start_step=start_step if i == task_index else 0, every=every,
                            on_every=lambda p, i=i: self._during_task(i, p), stop=self.stop)
            self._flush_log()
            self.evaluate_all("final", i)
            if self._measures_drift:
                self._kept.append(drift.snapshot(self.agent, i))
            self._checkpoint(i + 1, 0)
            if self.stop.is_set() and i + 1 < len(self.phases):
                raise Interrupted
        if self._measures_drift:
            self.sink.write_drift([
                drift.DriftRow(j, self.tasks[j].task_id,
                               *drift.measure(self.agent, self._kept[j], j),
                               n_states=len(self._kept[j]["obs"]))
                for j in range(len(self.tasks) - 1)])

    @property
    def _measures_drift(self) -> bool:
        """Drift compares a task's policy across later tasks: lifelong runs that train."""
        return self.agent.method.trains and len(self.phases) > 1

    def evaluate_all(self, kind: str, trained: int) -> None:
        """Evaluate every task of the order with the current policy; `trained` is the index of
        the phase being (or just) trained (the task's, in a lifelong run), -1 before any."""
        rows = []
        for j, task in enumerate(self.tasks):
            res = evaluate_task(self.agent, task.evaluation, j, self.schedule.episodes(kind),
                                task.eval_seed)
            rows.append(EvalRow(kind=kind, trained_task_index=trained, eval_task_index=j,
                                eval_task_id=task.task_id, global_step=self.agent.env_steps,
                                mean_return=res.mean_return, std_return=res.std_return,
                                success_rate=res.success_rate, n_episodes=res.n_episodes))
        self.sink.write_evaluations(rows)

    def _during_task(self, i: int, p: TaskProgress) -> None:
        s = self.schedule
        boundary = p.step % s.episode_steps == 0
        if boundary:
            self._episode_end(i, p)
        if s.eval_every and p.step % s.eval_every == 0 and p.step < p.steps:
            self.evaluate_all("periodic", i)
        if not boundary:
            if self.stop.is_set():
                self._stop_mid_episode()
            return
        due = bool(s.checkpoint_every) and p.step % s.checkpoint_every == 0 and p.step < p.steps
        if due or self.stop.is_set():
            self._flush_log()
            self._checkpoint(i, p.step)
        if self.stop.is_set():
            raise Interrupted

    def _stop_mid_episode(self) -> None:
        now = time.monotonic()
        if self._stop_seen is None:
            self._stop_seen = now
        elif now - self._stop_seen > STOP_GRACE_S:
            raise Interrupted(f"stopped mid-episode after waiting {STOP_GRACE_S:g} s for its "
                              "end; resumes from the last checkpoint")

    def _episode_end(self, i: int, p: TaskProgress) -> None:
        self.sink.on_episode(i, p, self.agent.env_steps)
        losses = p.losses or {}
        if losses and not all(math.isfinite(v) for v in losses.values()):
            bad = {k: v for k, v in losses.items() if not math.isfinite(v)}
            raise FloatingPointError(f"non-finite loss at task {i}, step {p.step}: {bad}")
        self._log.append(TrainRow(global_step=self.agent.env_steps, task_index=p.task,
                                  metrics={"episode_return": p.episode_return, **losses}))

    def _flush_log(self) -> None:
        if self._log:
            self.sink.write_train_log(self._log)
            self._log = []

    def _checkpoint(self, task_index: int, step: int) -> None:
        self.sink.save_checkpoint({"agent": self.agent.state_dict(), "task_index": task_index,
                                   "step": step,
                                   "envs": [t.train.get_state() for t in self.tasks],
                                   "drift": list(self._kept)})

    def _restore(self, state: dict[str, Any]) -> tuple[int, int]:
        self.agent.load_state_dict(state["agent"])
        for task, env_state in zip(self.tasks, state["envs"], strict=True):
            task.train.set_state(env_state)
        self._kept = [to_device(kept, self.agent.device) for kept in state["drift"]]
        return state["task_index"], state["step"]
