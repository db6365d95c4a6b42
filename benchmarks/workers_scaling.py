"""Worker scaling and database cost of `lrlbench run`.

1. The same small grid run with 1 and with 2 worker processes, each into a fresh SQLite file,
   in the same run: jobs per hour and the speed-up (target >= 1.8x on 2 cores).
2. One job run in-process with its store calls timed: the share of the job's wall time spent
   writing to the database (target < 1 %).
Prints the speed-up last.

    python benchmarks/workers_scaling.py [--jobs 4] [--steps 2000]
    python benchmarks/workers_scaling.py --preset quick --steps 1500 \
        --set sac.random_steps=300 --set sac.learning_starts=300 --set runner.eval_every=1500
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lrlbench.db import Store


def grid_time(workers: int, jobs: int, steps: int, folder: Path, preset: str,
              sets: list[str]) -> float:
    db = folder / f"w{workers}.sqlite"
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "lrlbench", "run", "--algo", "sac", "--preset",
                    preset, "--seeds", str(jobs), "--steps-per-task", str(steps),
                    "--workers", str(workers), "--db", str(db),
                    *(a for s in sets for a in ("--set", s))], check=True, capture_output=True)
    return time.perf_counter() - t0


class TimedStore(Store):
    """A Store that adds up the time the training thread spends in its writes."""

    seconds = 0.0


def _timed(method: Callable[..., Any]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return method(*args, **kwargs)
        finally:
            TimedStore.seconds += time.perf_counter() - t0

    return wrapper


for _name in ("write_evaluations", "write_train_log", "set_checkpoint", "finish_job"):
    setattr(TimedStore, _name, _timed(getattr(Store, _name)))


def db_share(steps: int, folder: Path) -> tuple[float, float]:
    from lrlbench.db import JobSpec
    from lrlbench.envs import load_suite
    from lrlbench.runner.experiment import build_protocol, load_presets
    from lrlbench.runner.worker import job_identity, run_job

    suite = load_suite()
    preset = load_presets()["smoke"]
    protocol = build_protocol(suite, preset, {"runner": {"eval_every": 400,
                                                         "checkpoint_every": 400}}, steps)
    url = f"sqlite:///{folder / 'timed.sqlite'}"
    store = TimedStore(url)
    store.init_schema()
    exp = store.get_or_create_experiment("timed", protocol.to_dict())
    store.add_jobs(exp, [JobSpec("sac", "forward", tuple(preset["tasks"]), 0)])
    job = store.claim_job(exp, "bench", 600)
    t0 = time.perf_counter()
    run_job(store, url, job, protocol, folder / "ckpt", threading.Event(),
            job_identity(store, exp, protocol, job))
    return TimedStore.seconds, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=4)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--db-steps", type=int, default=2000)
    parser.add_argument("--preset", default="smoke",
                        help="networks and tasks of this preset (quick: the paper's widths)")
    parser.add_argument("--set", dest="sets", action="append", default=[],
                        help="passed to lrlbench run, e.g. sac.random_steps=200")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        one = grid_time(1, args.jobs, args.steps, folder, args.preset, args.sets)
        two = grid_time(2, args.jobs, args.steps, folder, args.preset, args.sets)
        db_s, total_s = db_share(args.db_steps, folder)
    print(f"grid: {args.jobs} sac jobs, {args.preset} preset {' '.join(args.sets)}, "
          f"{args.steps} steps per task")
    print(f"  1 worker   {one:7.1f} s  {args.jobs / one * 3600:8.0f} jobs/hour")
    print(f"  2 workers  {two:7.1f} s  {args.jobs / two * 3600:8.0f} jobs/hour")
    print(f"database writes: {db_s * 1e3:.0f} ms of a {total_s:.1f} s job "
          f"({100 * db_s / total_s:.2f} % of its wall time)")
    print(f"speed-up with 2 workers = {one / two:.2f}x")


if __name__ == "__main__":
    main()
