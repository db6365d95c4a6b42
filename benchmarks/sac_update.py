"""Time one SAC gradient update at the paper's shapes: ours vs Stable-Baselines3 vs FLOP bound.

    python benchmarks/sac_update.py [--threads 1] [--iters 50] [--repeats 9] [--precision bf16]

(a) ``SACAgent.update`` (obs 21, act 9, batch 256, 10 task heads, buffer prefilled with random
data); (b) SB3 ``SAC.train(gradient_steps=1, batch_size=256)`` with
``net_arch=dict(pi=[256, 256, 512], qf=[256, 256])`` on a dummy 21/9-dim Box env with a
prefilled buffer. SB3's actor differs slightly: its trunk has biases and it has one head
(ours: bias-free trunk, a head per task, only one used per update). (c) FLOPs of one of our
updates (``FlopCounterMode``) divided by the rate of a 256x256x256 fp32 matmul measured in the
same run: the time the update would take if every FLOP ran at that matmul's speed.

The three are timed in interleaved rounds (ours, SB3, matmul, ours, ...) so that load from
other processes hits them alike; each round's mean is one sample, and the median over rounds
is reported (with the minimum, and the median thread CPU time, which is less disturbed by a
busy machine and gets its own line of ratios). The last two lines are the wall-clock ratios
ours/SB3 and ours/FLOP-bound. With ``--precision bf16`` the bound stays the fp32 one (the
paper's precision); a bf16-rate bound is printed for reference.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig

OBS_DIM, ACT_DIM, NUM_TASKS, BATCH = 21, 9, 10, 256
PREFILL = 10_000


def random_transitions(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.standard_normal((PREFILL, OBS_DIM), dtype=np.float32),
        "action": rng.uniform(-1, 1, (PREFILL, ACT_DIM)).astype(np.float32),
        "reward": rng.standard_normal(PREFILL, dtype=np.float32),
        "next_obs": rng.standard_normal((PREFILL, OBS_DIM), dtype=np.float32),
        "terminated": np.zeros(PREFILL, dtype=np.float32),
    }


def ours(config: SACConfig, data: dict[str, np.ndarray]) -> SACAgent:
    agent = SACAgent(OBS_DIM, ACT_DIM, NUM_TASKS, config, seed=0)
    fields = (data["obs"], data["action"], data["reward"], data["next_obs"], data["terminated"])
    for row in zip(*fields, strict=True):
        agent.buffers[0].add(*row)
    return agent


class DummyEnv(gym.Env):
    """A do-nothing env with the paper's observation and action spaces, for SB3's set-up."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):  # type: ignore[override]
        return np.zeros(OBS_DIM, np.float32), {}

    def step(self, action: np.ndarray):  # type: ignore[override]
        return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}


def sb3(config: SACConfig, data: dict[str, np.ndarray]) -> Callable[[], None]:
    from stable_baselines3 import SAC
    from stable_baselines3.common.logger import Logger

    model = SAC(
        "MlpPolicy",
        DummyEnv(),
        learning_rate=config.actor_lr,
        buffer_size=PREFILL,
        learning_starts=0,
        batch_size=BATCH,
        tau=config.tau,
        gamma=config.gamma,
        ent_coef="auto" if config.alpha_mode == "auto" else config.alpha,
        policy_kwargs={"net_arch": {"pi": [256, 256, 512], "qf": [256, 256]}},
        device="cpu",
        seed=0,
    )
    model.set_logger(Logger(folder=None, output_formats=[]))
    buffer = model.replay_buffer
    buffer.observations[:, 0] = data["obs"]
    buffer.actions[:, 0] = data["action"]
    buffer.rewards[:, 0] = data["reward"]
    buffer.next_observations[:, 0] = data["next_obs"]
    buffer.dones[:, 0] = data["terminated"]
    buffer.pos, buffer.full = 0, True
    return lambda: model.train(gradient_steps=1, batch_size=BATCH)


def interleaved(
    fns: dict[str, Callable[[], object]], iters: dict[str, int], repeats: int, warmup: int
) -> dict[str, tuple[list[float], list[float]]]:
    """Per function: (wall seconds per call, thread CPU seconds per call), one per round."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    samples: dict[str, tuple[list[float], list[float]]] = {name: ([], []) for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            n = iters[name]
            wall, cpu = time.perf_counter(), time.thread_time()
            for _ in range(n):
                fn()
            samples[name][1].append((time.thread_time() - cpu) / n)
            samples[name][0].append((time.perf_counter() - wall) / n)
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--iters", type=int, default=50, help="updates per timing round")
    parser.add_argument("--repeats", type=int, default=9, help="timing rounds (median taken)")
    parser.add_argument("--warmup", type=int, default=30, help="untimed updates first")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    parser.add_argument("--alpha-mode", choices=("fixed", "auto"), default="fixed")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    config = SACConfig(precision=args.precision, alpha_mode=args.alpha_mode)
    data = random_transitions(seed=0)
    agent = ours(config, data)
    a = torch.randn(256, 256)
    b = torch.randn(256, 256)
    fns: dict[str, Callable[[], object]] = {
        "ours": lambda: agent.update(0),
        "sb3": sb3(config, data),
        "mm256": lambda: torch.mm(a, b),
    }
    iters = {"ours": args.iters, "sb3": args.iters, "mm256": 4 * args.iters}
    if args.precision == "bf16":
        a16, b16 = a.bfloat16(), b.bfloat16()
        fns["mm256_bf16"] = lambda: torch.mm(a16, b16)
        iters["mm256_bf16"] = 4 * args.iters

    counter = FlopCounterMode(display=False)
    with counter:
        agent.update(0)
    flops = counter.get_total_flops()
    samples = interleaved(fns, iters, args.repeats, args.warmup)

    def med(name: str, cpu: bool = False) -> float:
        return statistics.median(samples[name][1 if cpu else 0])

    mm_flops = 2 * 256**3
    rate = mm_flops / med("mm256")
    bound = flops / rate
    print(
        f"torch {torch.__version__}, {args.threads} thread(s), batch {BATCH}, obs {OBS_DIM}, "
        f"act {ACT_DIM}, {NUM_TASKS} heads, precision {args.precision}, "
        f"alpha {args.alpha_mode}; {args.repeats} rounds x {args.iters} updates"
    )
    print(f"FLOPs per update (ours): {flops / 1e9:.3f} GFLOP")
    print(f"256^3 fp32 matmul: {rate / 1e9:.1f} GFLOP/s")
    if args.precision == "bf16":
        print(f"256^3 bf16 matmul: {mm_flops / med('mm256_bf16') / 1e9:.1f} GFLOP/s")
    print()
    print(f"{'':26s}{'median ms':>11s}{'min ms':>9s}{'cpu ms':>9s}")
    for label, name in (("ours SACAgent.update", "ours"), ("SB3 SAC.train(1, 256)", "sb3")):
        best = min(samples[name][0])
        print(f"{label:26s}{1e3 * med(name):11.2f}{1e3 * best:9.2f}{1e3 * med(name, True):9.2f}")
    print(f"{'FLOP bound (fp32 mm rate)':26s}{1e3 * bound:11.2f}")
    if args.precision == "bf16":
        print(
            f"{'FLOP bound (bf16 mm rate)':26s}{1e3 * flops * med('mm256_bf16') / mm_flops:11.2f}"
        )
    print()
    cpu_bound = flops * med("mm256", cpu=True) / mm_flops
    print(
        f"(on thread CPU time, which ignores time descheduled on a busy machine: "
        f"ours/SB3 = {med('ours', True) / med('sb3', True):.3f}, "
        f"ours/FLOP-bound = {med('ours', True) / cpu_bound:.3f})"
    )
    print(f"ours/SB3 = {med('ours') / med('sb3'):.3f}")
    print(f"ours/FLOP-bound = {med('ours') / bound:.3f}")


if __name__ == "__main__":
    main()
