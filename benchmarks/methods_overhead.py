"""Update time of every lifelong method at task index 5 of 10, relative to plain SAC.

Five past tasks are simulated with random transitions (the methods' after-task work —
memories, anchors, Fisher, consolidation — runs on them for real), then the update on task 5 is
timed for each method and for `sac` in the same run, interleaved, best of N. Prints a
table, then the worst ratio.

    python benchmarks/methods_overhead.py [--updates 60] [--repeats 5] [--methods agem,clos]
"""

from __future__ import annotations

import argparse
import time

import torch

from lrlbench.methods.registry import available
from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig

OBS, ACT, TASKS, CURRENT = 21, 9, 10, 5
TARGETS = {"sac": 1.0, "oracle": 1.2, "l2": 1.2, "ewc": 1.2, "agem": 1.6, "er": 1.6,
           "clos": 1.6, "apd": 2.0, "gem": 1 + 0.7 * CURRENT, "mas": 1.2, "packnet": 1.3,
           "clonex": 1.6}


def prepared_agent(name: str, transitions: int, config: SACConfig, current: int = CURRENT
                   ) -> SACAgent:
    """The method's agent at task `current`, after `current` past tasks of random rows."""
    method = available()[name].build()
    agent = SACAgent(OBS, ACT, TASKS, config, seed=0, method=method)
    gen = torch.Generator().manual_seed(1)
    for task in range(current + 1):
        agent.begin_task(task)
        fields = (torch.randn(transitions, OBS, generator=gen),
                  torch.rand(transitions, ACT, generator=gen) * 2 - 1,
                  torch.randn(transitions, generator=gen),
                  torch.randn(transitions, OBS, generator=gen),
                  torch.zeros(transitions))
        for row in zip(*(f.numpy() for f in fields), strict=True):
            agent.buffers[task].add(*row)
        if task < current:
            for _ in range(5):
                agent.update(task)
            agent.end_task(task)
    return agent


def time_updates(agents: dict[str, SACAgent], n: int, repeats: int) -> dict[str, float]:
    """Best of ``repeats`` timings of ``n`` updates per method, the methods interleaved in
    every repetition so that load from other processes hits each of them alike."""
    for agent in agents.values():
        for _ in range(5):
            agent.update(CURRENT)
    samples: dict[str, list[float]] = {m: [] for m in agents}
    for _ in range(repeats):
        for m, agent in agents.items():
            t0 = time.perf_counter()
            for _ in range(n):
                agent.update(CURRENT)
            samples[m].append((time.perf_counter() - t0) / n)
    return {m: min(s) for m, s in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=60)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--transitions", type=int, default=5_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--methods", default=None,
                        help="comma-separated subset (sac is always measured)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = SACConfig(batch_size=args.batch, buffer_capacity=args.transitions)
    methods = [m for m, info in available().items() if info.cls.trains
               and (args.methods is None or m == "sac" or m in args.methods.split(","))]
    times = time_updates({m: prepared_agent(m, args.transitions, config) for m in methods},
                         args.updates, args.repeats)
    base = times["sac"]
    print(f"update time at task {CURRENT} of {TASKS}, batch {args.batch}, "
          f"{args.threads} thread(s); sac = {base * 1e3:.2f} ms")
    print(f"{'method':8} {'ms':>8} {'x sac':>7} {'target':>7}")
    worst = ("sac", 1.0)
    for m, t in times.items():
        ratio = t / base
        target = TARGETS.get(m)
        flag = "" if target is None or ratio <= target else "  over target"
        print(f"{m:8} {t * 1e3:8.2f} {ratio:7.2f} {target or float('nan'):7.2f}{flag}")
        if m != "gem" and ratio / (target or 1) > worst[1] / (TARGETS.get(worst[0]) or 1):
            worst = (m, ratio)
    print(f"gem: {times['gem'] / base:.2f}x sac with {CURRENT} past tasks "
          f"(target {TARGETS['gem']:.1f}x)" if "gem" in times else "gem: not registered")
    print(f"worst ratio to sac (excluding gem): {worst[0]} {worst[1]:.2f}x")


if __name__ == "__main__":
    main()
