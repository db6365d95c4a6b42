"""`lrlbench tasks list|render|check`: inspect the benchmark's tasks."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from lrlbench.cli.common import SuiteOption, UserError, console, load_suite_or_fail

app = typer.Typer(help="Inspect the suite's tasks.", no_args_is_help=True)


@app.command("list")
def list_tasks(suite: SuiteOption = None) -> None:
    """Table of the suite's tasks."""
    from lrlbench.envs import ACT_DIM, OBS_DIM
    from lrlbench.envs.valve import reach

    s = load_suite_or_fail(suite)
    table = Table(title=f"suite {s.name} ({s.path})")
    for col in ("id", "shape", "geoms", "reach (mm)", "obs", "act", "steps"):
        table.add_column(col, justify="left" if col in ("id", "shape") else "right")
    for t in s.tasks.values():
        table.add_row(t.id, t.shape, str(t.n_geoms), f"{1000 * reach(t):.0f}", str(OBS_DIM),
                      str(ACT_DIM), str(s.timing.episode_steps))
    console.print(table)
    console.print("orders: " + "; ".join(f"{k} = {','.join(v)}" for k, v in s.orders.items()))


@app.command("render")
def render(
    out: Annotated[Path, typer.Option("--out", help="Image file to write.")] = Path("fig1.png"),
    suite: SuiteOption = None,
) -> None:
    """Render every task off-screen into one montage (the paper's Fig. 1)."""
    from lrlbench.envs.render import RenderError, montage

    s = load_suite_or_fail(suite)
    try:
        path = montage(s, out)
    except RenderError as e:
        raise UserError(str(e)) from None
    console.print(f"wrote {path}")


@app.command("check")
def check(
    suite: SuiteOption = None,
    seed: Annotated[int, typer.Option(help="Seed of the random episode.")] = 0,
) -> None:
    """One random and one scripted episode per task: run this first after editing a suite."""
    import numpy as np

    from lrlbench.envs import load_flat
    from lrlbench.envs.scripted import ScriptedGait

    s = load_suite_or_fail(suite)
    rng = np.random.default_rng(seed)
    table = Table(title=f"suite {s.name}: one episode each")
    for col in ("id", "shape", "random return", "scripted return", "scripted final angle",
                "scripted success"):
        table.add_column(col, justify="left" if col in ("id", "shape") else "right")
    failures = []
    for t in s.tasks.values():
        try:
            env = load_flat(t.id, seed=seed, suite=s)
            act_dim = env.action_dim
            random_ret, _ = env.rollout(
                lambda _obs, n=act_dim: rng.uniform(-1, 1, n).astype(np.float32))
            scripted_ret, ok = env.rollout(ScriptedGait(env))
        except Exception as e:  # a suite edit can break compilation: report, keep checking
            failures.append(f"{t.id}: {type(e).__name__}: {e}")
            continue
        if not np.isfinite([random_ret, scripted_ret]).all():
            failures.append(f"{t.id}: non-finite return")
        table.add_row(t.id, t.shape, f"{random_ret:.1f}", f"{scripted_ret:.1f}",
                      f"{env.valve_angle:.2f} rad", "yes" if ok else "no")
    console.print(table)
    if failures:
        raise UserError("task check failed: " + "; ".join(failures))
    console.print(f"[green]all {len(s.tasks)} tasks build and step[/]")
