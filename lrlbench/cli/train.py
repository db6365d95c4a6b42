"""`lrlbench train`: single-task SAC with periodic deterministic evaluation and a saved curve."""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from lrlbench.cli.common import SuiteOption, UserError, console, load_suite_or_fail

if TYPE_CHECKING:
    from lrlbench.db import EvalRow, TrainRow
    from lrlbench.envs import Suite
    from lrlbench.runner.drift import DriftRow
    from lrlbench.runner.loop import TaskProgress
    from lrlbench.sac.config import SACConfig

CURVE_COLUMNS = ["step", "eval_return", "eval_std", "success_rate", "train_return", "wall_s"]


def train(
    task: Annotated[str, typer.Option(help="Task id, e.g. T3.")] = "T3",
    steps: Annotated[int, typer.Option(help="Environment steps (one update each).")] = 80_000,
    seed: Annotated[int, typer.Option(help="Seed of networks, replay and environment.")] = 0,
    out: Annotated[Path | None, typer.Option(help="Output folder (default runs/train-TASK-sSEED).")]
    = None,
    eval_every: Annotated[int, typer.Option(help="Steps between evaluations.")] = 2_000,
    eval_episodes: Annotated[int, typer.Option(help="Episodes per evaluation.")] = 5,
    random_steps: Annotated[int | None, typer.Option(help="Uniform-random steps first "
                                                    "(default: the SAC config's 10,000).")] = None,
    device: Annotated[str, typer.Option(help="cpu, or cuda when present.")] = "cpu",
    precision: Annotated[str, typer.Option(help="fp32, bf16 (autocast), or auto: bf16 where "
                                           "the hardware has native bf16.")] = "fp32",
    threads: Annotated[int, typer.Option(help="torch threads.")] = 1,
    suite: SuiteOption = None,
) -> None:
    """Train SAC on one task and save the evaluation curve (CSV and PNG)."""
    if steps <= 0 or eval_every <= 0 or eval_episodes <= 0:
        raise UserError(f"--steps, --eval-every and --eval-episodes must be > 0 "
                        f"(got {steps}, {eval_every}, {eval_episodes})")
    s = load_suite_or_fail(suite)
    if task not in s.tasks:
        raise UserError(f"unknown task {task!r}; valid: {', '.join(s.tasks)}")

    import torch

    from lrlbench.runner.experiment import ExperimentError, check_device
    from lrlbench.sac.config import SACConfig
    from lrlbench.sac.precision import resolve_precision

    torch.set_num_threads(threads)
    overrides: dict[str, object] = {"device": device}
    if random_steps is not None:
        overrides["random_steps"] = random_steps
    try:
        overrides["precision"] = resolve_precision(precision, device)
        config = SACConfig(**overrides)
        check_device(config.device)
    except (ValueError, ExperimentError) as e:
        raise UserError(str(e)) from None
    out = out or Path("runs") / f"train-{task}-s{seed}"
    out.mkdir(parents=True, exist_ok=True)
    rows = _train(task, s, config, seed, steps, eval_every, eval_episodes, out)
    _plot(rows, out / "curve.png", f"SAC on {task} ({s.tasks[task].shape}), seed {seed}")
    best = max(r["eval_return"] for r in rows)
    console.print(f"final eval {rows[-1]['eval_return']:.1f}, best {best:.1f}; "
                  f"wrote {out / 'curve.csv'} and {out / 'curve.png'}")


class CurveSink:
    """The engine's output as `curve.csv` rows (one per evaluation) and a progress bar; the
    train log and checkpoints are not kept (the actor is saved at the end)."""

    def __init__(self, writer: csv.DictWriter[str], flush: Callable[[], None],
                 on_progress: Callable[[int, float | None], None]) -> None:
        self.writer, self.flush, self.on_progress = writer, flush, on_progress
        self.rows: list[dict[str, float]] = []
        self.started = time.perf_counter()
        self.last_return: float | None = None

    def write_evaluations(self, rows: Sequence[EvalRow]) -> None:
        (result,) = rows  # one task
        row = {"step": result.global_step, "eval_return": result.mean_return,
               "eval_std": result.std_return, "success_rate": result.success_rate,
               "train_return": float("nan") if self.last_return is None else self.last_return,
               "wall_s": time.perf_counter() - self.started}
        self.rows.append(row)
        self.writer.writerow(row)
        self.flush()
        if not console.is_terminal:
            console.print(f"step {row['step']}: eval {result.mean_return:.1f} ± "
                          f"{result.std_return:.1f} success {result.success_rate:.0%} "
                          f"({row['wall_s']:.0f} s)")
        self.on_progress(result.global_step, result.mean_return)

    def write_train_log(self, rows: Sequence[TrainRow]) -> None:
        pass

    def save_checkpoint(self, state: dict[str, Any]) -> None:
        pass

    def write_drift(self, rows: Sequence[DriftRow]) -> None:
        pass  # one task: nothing for its policy to drift across

    def on_episode(self, task_index: int, progress: TaskProgress, global_step: int) -> None:
        self.last_return = progress.episode_return
        self.on_progress(global_step, None)


def _train(task: str, suite: Suite, config: SACConfig, seed: int, steps: int, eval_every: int,
           eval_episodes: int, out: Path) -> list[dict[str, float]]:
    """Single-task SAC through the lifelong engine (a one-task order); returns the curve."""
    import torch
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from lrlbench.envs import load_flat
    from lrlbench.runner.engine import LifelongRun, Schedule, TaskEnv
    from lrlbench.sac.agent import SACAgent

    eval_seed = seed + 100_000
    env = TaskEnv(task, load_flat(task, seed=seed, suite=suite),
                  load_flat(task, seed=eval_seed, suite=suite), eval_seed)
    agent = SACAgent(env.train.observation_dim, env.train.action_dim, 1, config, seed=seed)
    schedule = Schedule(steps_per_task=steps, eval_every=eval_every,
                        n_eval_episodes=eval_episodes, checkpoint_every=0,
                        episode_steps=suite.timing.episode_steps)
    with (out / "curve.csv").open("w", newline="") as curve_file, Progress(
            TextColumn("{task.description}"), BarColumn(),
            TextColumn("{task.completed:>6.0f}/{task.total:.0f}"),
            TextColumn("{task.fields[rate]:>5.0f} steps/s"), TimeRemainingColumn(),
            TextColumn("eval {task.fields[eval]}"), console=console,
            disable=not console.is_terminal) as bar:
        writer = csv.DictWriter(curve_file, CURVE_COLUMNS)
        writer.writeheader()
        job = bar.add_task(f"SAC {task}", total=steps, rate=0.0, eval="-")

        def show(step: int, eval_return: float | None) -> None:
            elapsed = time.perf_counter() - sink.started
            extra = {} if eval_return is None else {"eval": f"{eval_return:.0f}"}
            bar.update(job, completed=step, rate=step / max(elapsed, 1e-9), **extra)

        sink = CurveSink(writer, curve_file.flush, show)
        LifelongRun(agent, [env], schedule, sink).run()
    torch.save(agent.actor.state_dict(), out / "actor.pt")
    return sink.rows


def _plot(rows: list[dict[str, float]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    step = np.array([r["step"] for r in rows])
    mean = np.array([r["eval_return"] for r in rows])
    std = np.array([r["eval_std"] for r in rows])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(step, mean, label="deterministic eval return")
    ax.fill_between(step, mean - std, mean + std, alpha=0.25)
    ax.axhline(900, color="grey", ls="--", lw=1, label="convergence threshold (900)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
