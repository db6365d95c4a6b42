"""`lrlbench render-episode`: a look at a stored policy, replayed off-screen on one task."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lrlbench.cli.common import (
    DEFAULT_DB,
    DbOption,
    UserError,
    console,
    db_url,
    load_recorded_suite,
)


def render_episode(
    job: Annotated[int, typer.Option("--job", help="Job id (see lrlbench status).")],
    task: Annotated[str, typer.Option("--task", help="Task id of the job's order, e.g. T3.")],
    out: Annotated[Path, typer.Option("--out", help="Output file: .gif, or .mp4 (ffmpeg).")],
    after_task: Annotated[int | None, typer.Option(
        "--after-task", help="The policy after this task of the order (0-based; default: the "
        "job's last checkpoint).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the episode's start (reset noise).")] = 0,
    db: DbOption = DEFAULT_DB,
) -> None:
    """Replay a job's stored policy (its deterministic head for the task) for one episode and
    write it as an animation; the job's checkpoint must hold that point of its run."""
    from lrlbench.db import StoreError, open_store
    from lrlbench.envs import FlatEnv, load_flat
    from lrlbench.envs.render import RenderError, render_episode, write_animation
    from lrlbench.runner import checkpoint
    from lrlbench.runner.experiment import ExperimentError, Protocol
    from lrlbench.runner.loop import evaluation_policy
    from lrlbench.sac.agent import SACAgent

    if out.suffix.lower() not in (".gif", ".mp4"):
        raise UserError(f"--out {out}: use a .gif or .mp4 file name")
    try:
        store = open_store(db_url(db), create=False)
        row = store.job(job)
        experiment = store.experiment(row.experiment_id)
        stored = store.experiment_config(row.experiment_id)
        database = store.database_id()
    except (StoreError, ValueError) as e:  # ValueError: no such job
        raise UserError(f"{e}; see lrlbench status --db {db}") from None
    if task not in row.order:
        raise UserError(f"task {task!r} is not in job {job}'s order; valid: "
                        f"{', '.join(row.order)}")
    if not row.checkpoint or not Path(row.checkpoint).exists():
        raise UserError(f"job {job} kept no checkpoint (state {row.state}); nothing to replay")
    suite_path = stored["suite"]["path"]
    suite = load_recorded_suite(suite_path)
    try:
        protocol = Protocol.from_dict(stored, suite)
        identity = checkpoint.Identity(database=database, experiment=experiment.name,
                                       job_id=row.id, protocol_hash=protocol.config_hash(),
                                       method=row.method, order=tuple(row.order), seed=row.seed)
        state = checkpoint.load(Path(row.checkpoint), identity)
    except (ExperimentError, checkpoint.CheckpointError) as e:
        raise UserError(str(e)) from None
    done_tasks = state["task_index"] if state["step"] == 0 else None
    if after_task is not None and done_tasks != after_task + 1:
        where = (f"after task {done_tasks - 1}" if done_tasks else
                 f"at step {state['step']} of task {state['task_index']}")
        raise UserError(f"job {job} kept no checkpoint after task {after_task}: its checkpoint "
                        f"is {where} (each job keeps only its latest checkpoint)")
    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, len(row.order), protocol.sac,
                     seed=row.seed, method=protocol.build_method(row.method))
    try:
        agent.load_state_dict(state["agent"])
    except (ValueError, KeyError, TypeError) as e:
        raise UserError(f"job {job}'s checkpoint {row.checkpoint} does not fit this lrlbench: "
                        f"{e}") from None
    policy = evaluation_policy(agent, row.order.index(task), seed)  # what its evaluations ran
    try:
        frames, total, success = render_episode(load_flat(task, seed=seed, suite=suite), policy)
        write_animation(frames, out, fps=1.0 / suite.timing.control_timestep)
    except RenderError as e:
        raise UserError(str(e)) from None
    console.print(f"job {job} ({row.method}), {task}: return {total:.1f}, "
                  f"{'success' if success else 'no success'}; wrote {out} ({len(frames)} frames)")
