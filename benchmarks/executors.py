"""Ray's overhead per job against the local process pool, the same grid in the same run.

Both executors run the same jobs (sac, seeds 0..N-1, the quick preset's networks and tasks)
on 2 CPUs into fresh SQLite files, through the command line as a user runs them. The local
run's wall time includes its spawn and imports; the Ray run's includes starting a local Ray
instance, its worker processes and their imports, one Ray task per job.

Reported: wall times, training speed, the fixed cost per job (start-up, scheduling) as a share
of a quick job, and last the overhead per job, (Ray − local) / local wall time. The default is
the quick preset itself (2 jobs x 2 tasks x 30,000 steps, ~25 minutes for both executors on 2
cores); `--steps` runs a shorter version. Target: < 5 % at the quick preset.

    python benchmarks/executors.py [--jobs 2] [--steps 30000]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from lrlbench.db import Store
from lrlbench.runner.experiment import load_presets

CPUS = 2


def grid(executor: str, jobs: int, steps: int, folder: Path) -> tuple[float, float]:
    """Wall seconds of the whole command, and the mean steps/s of its jobs."""
    db = folder / f"{executor}.sqlite"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "lrlbench", "run", "--algo", "sac", "--preset",
                    "quick", "--seeds", str(jobs), "--steps-per-task", str(steps),
                    "--workers", str(CPUS), "--executor", executor, "--db", str(db)],
                   check=True, capture_output=True)
    wall = time.perf_counter() - t0
    store = Store(f"sqlite:///{db}")
    done = store.jobs(store.experiment_id(store.latest_experiment()))
    assert [j.state for j in done] == ["done"] * jobs, [j.state for j in done]
    rate = sum(j.steps_per_s or 0 for j in done) / len(done)
    return wall, rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2, help="jobs per executor")
    quick = load_presets()["quick"]
    quick_steps, n_tasks = quick["steps_per_task"], len(quick["tasks"])
    parser.add_argument("--steps", type=int, default=quick_steps, help="steps per task")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        local, local_rate = grid("local", args.jobs, args.steps, Path(tmp))
        ray, ray_rate = grid("ray", args.jobs, args.steps, Path(tmp))
    waves = -(-args.jobs // CPUS)  # jobs each CPU runs one after another
    # Ray − local = start-up (a fixed cost per job) + a difference in training speed.
    speed = ray_rate / local_rate
    fixed = (ray - local) / waves - n_tasks * args.steps * (1 / ray_rate - 1 / local_rate)
    quick_job = n_tasks * quick_steps / local_rate  # seconds, at the local pool's speed
    at_quick = "the quick preset" if args.steps == quick_steps else f"{args.steps} steps/task"
    print(f"{args.jobs} jobs x {n_tasks} tasks x {args.steps} steps on {CPUS} CPUs")
    print(f"local pool: {local:7.1f} s wall, {local_rate:6.1f} steps/s per job")
    print(f"ray       : {ray:7.1f} s wall, {ray_rate:6.1f} steps/s per job")
    print(f"training speed, ray / local: {speed:.3f}")
    print(f"fixed cost per job: {fixed:+.1f} s = {fixed / quick_job:+.2%} of a quick job "
          f"({n_tasks} x {quick_steps} steps, {quick_job / 60:.0f} min here)")
    print(f"ray overhead per job at {at_quick} (target < 5 % at quick): "
          f"{(ray - local) / local:+.2%}")


if __name__ == "__main__":
    main()
