"""The speed a user feels: one paper-shape job through the real runner (results database,
periodic evaluations, checkpoints, heartbeat) against SB3's `learn()` on the same task.

Ours is a worker's `run_job` on a claimed job of a fresh SQLite database: the paper preset's
networks and batch, one update per step, two tasks of `--steps` steps each, evaluations and
checkpoints at the preset's cadence scaled to the run. SB3 trains SAC with the same widths and
batch through the Gymnasium adapter on the same two tasks, the same random steps and updates.
Repetitions alternate (ours, SB3, ours, SB3, ...) so load hits both alike; the best of each is
kept. Prints the ratio last.

    python benchmarks/job_throughput.py [--steps 2000] [--repeats 2] [--threads 1]
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import torch

WARMUP = 500  # uniform-random steps before updates start, on both sides


def ours(steps: int, folder: Path) -> float:
    """Steps per second of one two-task job run by a worker, database and all."""
    from lrlbench.db import JobSpec, Store
    from lrlbench.envs import load_suite
    from lrlbench.runner.experiment import build_protocol, load_presets
    from lrlbench.runner.worker import job_identity, run_job

    preset = load_presets()["paper"]
    sets = {"sac": {"random_steps": WARMUP, "learning_starts": WARMUP},
            "runner": {"eval_every": steps // 2, "checkpoint_every": steps // 2 // 40 * 40}}
    protocol = build_protocol(load_suite(), preset, sets, steps)
    url = f"sqlite:///{folder / f'job-{time.monotonic_ns()}.sqlite'}"
    store = Store(url)
    store.init_schema()
    exp = store.get_or_create_experiment("bench", protocol.to_dict())
    store.add_jobs(exp, [JobSpec("sac", "forward", ("T2", "T8"), 0)])
    job = store.claim_job(exp, "bench", 600)
    assert job is not None
    t0 = time.perf_counter()
    run_job(store, url, job, protocol, folder / "checkpoints", threading.Event(),
            job_identity(store, exp, protocol, job))
    elapsed = time.perf_counter() - t0
    store.close()
    return 2 * steps / elapsed


def sb3(steps: int) -> float:
    """Steps per second of SB3's SAC trained on the same two tasks one after the other, a
    fresh model per task (as each of our tasks has its own critic and buffer), so both sides
    take the same random steps and the same number of updates."""
    import gymnasium
    from stable_baselines3 import SAC

    import lrlbench.envs.gym  # noqa: F401  (registers the ids)

    elapsed = 0.0
    for task in ("T2", "T8"):
        env = gymnasium.make(f"lrlbench/DClawTurn-{task}-v0", max_episode_steps=40)
        model = SAC("MlpPolicy", env, learning_starts=WARMUP, batch_size=256, train_freq=1,
                    gradient_steps=1, buffer_size=100_000, seed=0, device="cpu",
                    policy_kwargs={"net_arch": {"pi": [256, 256, 512], "qf": [256, 256]}})
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps)
        elapsed += time.perf_counter() - t0
    return 2 * steps / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="steps per task (2 tasks)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    best_ours, best_sb3 = 0.0, 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            best_ours = max(best_ours, ours(args.steps, Path(tmp)))
            best_sb3 = max(best_sb3, sb3(args.steps))
    print(f"one job, 2 tasks x {args.steps} steps ({WARMUP} random first), paper networks, "
          f"{args.threads} thread(s), best of {args.repeats}")
    print(f"  lrlbench job (runner, database, evaluations, checkpoints) {best_ours:6.1f} steps/s")
    print(f"  SB3 learn()                                               {best_sb3:6.1f} steps/s")
    print(f"job speed over SB3 = {best_ours / best_sb3:.2f}x")


if __name__ == "__main__":
    main()
