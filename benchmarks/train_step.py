"""Full training step (act + env step + store + update): lrlbench against SB3's `learn()`.

Both train SAC on the same task through the same physics (SB3 through the Gymnasium adapter),
with batch 256, one update per step, the paper's network widths and the same thread count,
measured in the same run: chunks of steps alternate between the two (so load from other
processes hits both alike) and the best chunk of each is compared. Prints the speed-up last.

    python benchmarks/train_step.py [--task T3] [--steps 500] [--repeats 5] [--precision bf16]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch


def ours(task: str, warmup: int, precision: str) -> Callable[[int], float]:
    """A warmed-up lrlbench agent; the returned function trains ``n`` more steps and gives
    the seconds per step."""
    from lrlbench.envs import load_flat
    from lrlbench.runner.loop import train_tasks
    from lrlbench.sac.agent import SACAgent
    from lrlbench.sac.config import SACConfig

    config = SACConfig(random_steps=warmup, learning_starts=warmup, precision=precision)
    env = load_flat(task, seed=0)
    agent = SACAgent(env.observation_dim, env.action_dim, 1, config, seed=0)
    done = 2 * warmup
    train_tasks(agent, [env], [0], done)  # fill the buffer, warm the update path

    def chunk(n: int) -> float:
        nonlocal done
        t0 = time.perf_counter()
        train_tasks(agent, [env], [0], done + n, start_step=done)
        done += n
        return (time.perf_counter() - t0) / n

    return chunk


def sb3(task: str, warmup: int) -> Callable[[int], float]:
    """A warmed-up SB3 SAC (fp32, its only CPU precision); as ``ours``."""
    import gymnasium
    from stable_baselines3 import SAC

    import lrlbench.envs.gym  # noqa: F401  (registers the ids)

    env = gymnasium.make(f"lrlbench/DClawTurn-{task}-v0", max_episode_steps=40)
    model = SAC(
        "MlpPolicy",
        env,
        learning_starts=warmup,
        batch_size=256,
        train_freq=1,
        gradient_steps=1,
        buffer_size=100_000,
        seed=0,
        device="cpu",
        policy_kwargs={"net_arch": {"pi": [256, 256, 512], "qf": [256, 256]}},
    )
    model.learn(total_timesteps=2 * warmup)

    def chunk(n: int) -> float:
        t0 = time.perf_counter()
        model.learn(total_timesteps=n, reset_num_timesteps=False)
        return (time.perf_counter() - t0) / n

    return chunk


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="T3")
    parser.add_argument("--steps", type=int, default=500, help="steps per timed chunk")
    parser.add_argument("--repeats", type=int, default=5, help="chunks per side, alternating")
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sides = {"ours": ours(args.task, args.warmup, args.precision),
             "sb3": sb3(args.task, args.warmup)}
    times: dict[str, list[float]] = {side: [] for side in sides}
    for _ in range(args.repeats):
        for side, chunk in sides.items():
            times[side].append(chunk(args.steps))
    t_ours, t_sb3 = min(times["ours"]), min(times["sb3"])
    print(f"task {args.task}, {args.repeats} x {args.steps} timed steps per side, "
          f"{args.threads} thread(s), lrlbench in {args.precision}, SB3 in fp32; best chunk")
    print(f"  lrlbench train step   {t_ours * 1e3:7.2f} ms  ({1 / t_ours:6.1f} steps/s)")
    print(f"  SB3 learn() step      {t_sb3 * 1e3:7.2f} ms  ({1 / t_sb3:6.1f} steps/s)")
    print(f"speed-up over SB3 = {t_sb3 / t_ours:.2f}x")


if __name__ == "__main__":
    main()
