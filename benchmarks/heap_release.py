"""What giving the heap's free pages back at every episode's end costs, and what it saves.

The training loop calls `release_free_heap` (glibc's malloc_trim) once per episode
(`lrlbench.runner.allocator`). Each repetition runs GEM's update in a fresh process, once with
the release after every episode's updates and once without (the peer), alternating so that load
from other processes hits both alike; each reports its time per update and how far its resident
memory grew. Prints both, then the ratio of update times (release / without).

    python benchmarks/heap_release.py [--method gem] [--past 2] [--updates 1200] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

CHILD = """
import json, os, sys, time
import torch
sys.path.insert(0, {bench!r})
import methods_overhead
from lrlbench.runner.allocator import release_free_heap
from lrlbench.sac.config import SACConfig

torch.set_num_threads(1)
method, past, updates, release, episode = {method!r}, {past}, {updates}, {release}, {episode}
agent = methods_overhead.prepared_agent(method, 1000, SACConfig(), current=past)
page = os.sysconf("SC_PAGE_SIZE")
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * page / 2**20
for _ in range(episode):
    agent.update(past)
start, peak = rss(), 0.0
t0 = time.perf_counter()
for u in range(updates):
    agent.update(past)
    if (u + 1) % episode == 0:
        if release:
            release_free_heap()
        peak = max(peak, rss())
print(json.dumps({{"s_per_update": (time.perf_counter() - t0) / updates,
                   "growth_mib": peak - start}}))
"""


def run_child(args: argparse.Namespace, release: bool) -> dict[str, float]:
    code = CHILD.format(bench=sys.path[0], method=args.method, past=args.past,
                        updates=args.updates, release=release, episode=args.episode)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return json.loads(out.stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="gem")
    parser.add_argument("--past", type=int, default=2, help="past tasks (GEM's third task: 2)")
    parser.add_argument("--updates", type=int, default=1200)
    parser.add_argument("--episode", type=int, default=40, help="updates per episode")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    results: dict[bool, list[dict[str, float]]] = {True: [], False: []}
    for _ in range(args.repeats):
        for release in (True, False):
            results[release].append(run_child(args, release))
    for release, label in ((False, "without"), (True, "release")):
        runs = results[release]
        ms = statistics.median(r["s_per_update"] for r in runs) * 1e3
        growth = statistics.median(r["growth_mib"] for r in runs)
        print(f"{label:8s} {args.method} past={args.past}: {ms:7.2f} ms/update (median of "
              f"{len(runs)}), resident memory grew {growth:6.1f} MiB over {args.updates} updates")
    ratio = (statistics.median(r["s_per_update"] for r in results[True])
             / statistics.median(r["s_per_update"] for r in results[False]))
    print(f"update time, release / without: {ratio:.3f}")


if __name__ == "__main__":
    main()
