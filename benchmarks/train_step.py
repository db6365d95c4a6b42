"""Full training step (act + env step + store + update): lrlbench against SB3's `learn()`.

Both train SAC on the same task through the same physics (SB3 through the Gymnasium adapter),
with batch 256, one update per step, the paper's network widths and the same thread count,
measured in the same run. Prints the speed-up last.

    python benchmarks/train_step.py [--task T3] [--steps 1500] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import torch


def ours(task: str, steps: int, warmup: int) -> float:
    from lrlbench.envs import load_flat
    from lrlbench.runner.loop import train_tasks
    from lrlbench.sac.agent import SACAgent
    from lrlbench.sac.config import SACConfig

    config = SACConfig(random_steps=warmup, learning_starts=warmup)
    env = load_flat(task, seed=0)
    agent = SACAgent(env.observation_dim, env.action_dim, 1, config, seed=0)
    train_tasks(agent, [env], [0], 2 * warmup)  # fill the buffer, warm the update path
    t0 = time.perf_counter()
    train_tasks(agent, [env], [0], 2 * warmup + steps, start_step=2 * warmup)
    return (time.perf_counter() - t0) / steps


def sb3(task: str, steps: int, warmup: int) -> float:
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
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return (time.perf_counter() - t0) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="T3")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    t_ours = ours(args.task, args.steps, args.warmup)
    t_sb3 = sb3(args.task, args.steps, args.warmup)
    print(f"task {args.task}, {args.steps} timed steps, {args.threads} thread(s)")
    print(f"  lrlbench train step   {t_ours * 1e3:7.2f} ms  ({1 / t_ours:6.1f} steps/s)")
    print(f"  SB3 learn() step      {t_sb3 * 1e3:7.2f} ms  ({1 / t_sb3:6.1f} steps/s)")
    print(f"speed-up over SB3 = {t_sb3 / t_ours:.2f}x")


if __name__ == "__main__":
    main()
