"""The training loop of one phase: act, step, store, update; and one task's evaluation.

The lifelong engine calls `train_tasks` once per phase (a task of an order, or all tasks at
once, multitask); its per-step callback is where the engine evaluates periodically.
Evaluation uses its own environment instance so it never disturbs the training episode.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from lrlbench.envs import FlatEnv
from lrlbench.runner.allocator import release_free_heap
from lrlbench.sac.agent import SACAgent


@dataclass(frozen=True)
class EvalResult:
    mean_return: float
    std_return: float
    success_rate: float
    n_episodes: int


def evaluate(policy: Callable[[np.ndarray], np.ndarray], env: FlatEnv, n_episodes: int,
             seed: int | None = None) -> EvalResult:
    """Returns of `policy(obs) -> action` over `n_episodes` episodes.

    With `seed`, the environment is reseeded first, so every evaluation of a run starts from
    the same initial states and p[i, j] changes only when the policy does.
    """
    if seed is not None:
        env.seed(seed)
    episodes = [env.rollout(policy) for _ in range(n_episodes)]
    returns = [r for r, _ in episodes]
    return EvalResult(float(np.mean(returns)), float(np.std(returns)),
                      sum(ok for _, ok in episodes) / n_episodes, n_episodes)


def uniform_random(act_dim: int, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """The random reference's policy, reseeded for each evaluation like its environment, so
    its p[i, j] do not change with i (zero transfer, as a reference should show)."""
    rng = np.random.default_rng(seed)
    return lambda _obs: rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)


def greedy(agent: SACAgent, task: int) -> Callable[[np.ndarray], np.ndarray]:
    """The deterministic policy of `task`'s head, used for every evaluation."""
    return lambda obs: agent.act(obs, task, deterministic=True)


def evaluation_policy(agent: SACAgent, task: int, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """What every evaluation of `task` runs: its deterministic head, or uniform random actions
    (reseeded with `seed`) for a method that does not train (the random reference)."""
    return greedy(agent, task) if agent.method.trains else uniform_random(agent.act_dim, seed)


def evaluate_task(agent: SACAgent, env: FlatEnv, task: int, n_episodes: int,
                  seed: int) -> EvalResult:
    """One p[i, j]: `evaluation_policy` from reseeded starts."""
    return evaluate(evaluation_policy(agent, task, seed), env, n_episodes, seed=seed)


@dataclass
class TaskProgress:
    """Where a phase of training stands; passed to the callbacks."""

    step: int
    """Steps taken in this phase (a task of a sequence, or all tasks of a joint job)."""
    steps: int
    task: int = 0
    """The task of the current (or just ended) episode."""
    episode_return: float | None = None
    losses: dict[str, float] | None = None


def train_tasks(
    agent: SACAgent,
    envs: Sequence[FlatEnv],
    tasks: Sequence[int],
    steps: int,
    *,
    start_step: int = 0,
    every: int = 0,
    on_every: Callable[[TaskProgress], None] | None = None,
    stop: threading.Event | None = None,
) -> None:
    """Train `agent` from `start_step` to `steps` environment steps, whole episodes taken in
    turn from `tasks` (one task: a task of a sequence; several: a multi-task job), each task
    on its own environment, buffer and critic.

    `on_every` runs after every `every`-th step (evaluation, checkpoints) and, once `stop` is
    set, after every step (so a stop is handled within one step). An episode's reset happens
    lazily at the next step, so a checkpoint taken at an episode boundary (a multiple of the
    episode length) resumes exactly, environment RNG included; which task an episode belongs
    to follows from the step alone.
    """
    updates_per_step = agent.config.updates_per_step
    episode = envs[0].episode_steps
    obs: np.ndarray | None = None
    episode_return = 0.0
    progress = TaskProgress(step=start_step, steps=steps, task=tasks[0])
    if start_step == 0:
        for task in tasks:
            agent.begin_task(task)
    task, env = tasks[0], envs[0]
    for step in range(start_step, steps):
        if obs is None:
            k = step // episode % len(tasks)
            task, env = tasks[k], envs[k]
            progress.task = task
            obs = env.reset()
        action = agent.explore(obs, task)
        next_obs, reward, done, _ = env.step(action)
        agent.observe(task, obs, action, reward, next_obs, False)
        episode_return += reward
        obs = None if done else next_obs
        if done:
            progress.episode_return, episode_return = episode_return, 0.0
            release_free_heap()  # a flat resident size over a long run (runner.allocator)
        if agent.can_update(task):
            # Losses are read at episode ends only: convert them (a device sync) there.
            last = (step + 1) % episode == 0
            for u in range(updates_per_step):
                losses = agent.update(task, metrics=last and u == updates_per_step - 1)
            if last:
                progress.losses = losses
        progress.step = step + 1
        if on_every is not None and ((every and progress.step % every == 0)
                                     or (stop is not None and stop.is_set())):
            on_every(progress)
    for task in tasks:
        agent.end_task(task)
