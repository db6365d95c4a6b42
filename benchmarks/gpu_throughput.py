"""GPU training throughput: one paper-shape job on the GPU, and N jobs sharing it, against the CPU.

A job is the training loop every run uses (`lrlbench.runner.loop.train_tasks`: act, environment
step, store, update) of a paper-shape agent on one task: 10 heads, and 10 critics and replay
buffers on the device, the paper's widths, batch 256, one update per step (as train_step.py,
with the paper's ten heads). Each job runs in its own spawned process pinned to its own CPU core
(`os.sched_setaffinity`: MuJoCo and the Python loop are single-threaded; torch, OpenMP and BLAS
get 1 thread). The N GPU jobs warm up, then start their timed steps together (a barrier); their
aggregate is all their steps over the span from the first start to the last end. The same job on
the CPU (1 thread, fp32: the project's default) is measured in the same run. Then the update
alone, on one core: wall time per update (synchronised) and GPU time between CUDA events, on the
GPU and on the CPU; with `--compile`, the same update through `torch.compile` as well.

CUDA graphs of the update are not offered: `SACAgent.update` ends in a device-to-host copy of
its metrics (not allowed while capturing), samples rows below the buffer's current size, a
Python int a captured graph would freeze, and its fused Adam is not `capturable`; capturing it
needs changes to the library, not a benchmark option.

Without a CUDA device it says so in one line and exits with code 1. Prints the ratios last.

    python benchmarks/gpu_throughput.py [--jobs 1,2,4,8] [--steps 1000] [--cpu-steps 300]
        [--warmup 300] [--updates 200] [--precision fp32] [--compile [MODE]] [--task T3]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import sys
import time
from typing import Any

import torch

NUM_TASKS = 10  # the paper's ten heads, critics and buffers
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
BARRIER_TIMEOUT_S = 900.0
WARM_UPDATES = 20


def build(task: str, device: str, precision: str, warmup: int) -> tuple[Any, Any]:
    """A paper-shape agent on `device` and the task's environment."""
    from lrlbench.envs import load_flat
    from lrlbench.sac.agent import SACAgent
    from lrlbench.sac.config import SACConfig

    config = SACConfig(random_steps=warmup, learning_starts=warmup, device=device,
                       precision=precision)
    env = load_flat(task, seed=0)
    return SACAgent(env.observation_dim, env.action_dim, NUM_TASKS, config, seed=0), env


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def pin(core: int) -> None:
    os.sched_setaffinity(0, {core})
    torch.set_num_threads(1)


def job(core: int, task: str, device: str, precision: str, warmup: int, steps: int,
        barrier: Any, results: Any) -> None:
    """One pinned process: fill the buffer and warm the update path, wait for the other jobs,
    then time `steps` training steps. Puts (t0, t1, steps, error) on `results`."""
    try:
        pin(core)
        from lrlbench.runner.loop import train_tasks

        agent, env = build(task, device, precision, warmup)
        start = 2 * warmup  # `warmup` uniform-random steps, then `warmup` steps with updates
        train_tasks(agent, [env], [0], start)
        sync(device)
        barrier.wait(timeout=BARRIER_TIMEOUT_S)
        t0 = time.monotonic()
        train_tasks(agent, [env], [0], start + steps, start_step=start)
        sync(device)
        results.put((t0, time.monotonic(), steps, None))
    except Exception as e:  # reported by the parent in one line
        barrier.abort()
        results.put((0.0, 0.0, 0, f"{type(e).__name__}: {e}".splitlines()[0]))


def time_update(update: Any, device: str, n: int) -> tuple[float, float | None]:
    """Seconds per call of `update(0, metrics=False)` (as the training loop calls it between
    episode ends: no host sync): wall (synchronised at the end) and, on a GPU, the time between
    CUDA events recorded around the calls."""
    for _ in range(WARM_UPDATES):
        update(0, metrics=False)
    sync(device)
    events = None
    if device.startswith("cuda"):
        events = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        events[0].record()
    t0 = time.perf_counter()
    for _ in range(n):
        update(0, metrics=False)
    if events is not None:
        events[1].record()
    sync(device)
    wall = (time.perf_counter() - t0) / n
    return wall, (None if events is None else events[0].elapsed_time(events[1]) / 1e3 / n)


def update_alone(core: int, task: str, device: str, precision: str, warmup: int, updates: int,
                 compile_mode: str | None, results: Any) -> None:
    """One pinned process: the update alone, eager and (`compile_mode`) compiled. Puts
    {variant: (wall_s, gpu_s) or an error line} on `results`."""
    out: dict[str, Any] = {}
    try:
        pin(core)
        from lrlbench.runner.loop import train_tasks

        agent, env = build(task, device, precision, warmup)
        train_tasks(agent, [env], [0], 2 * warmup)
        out["eager"] = time_update(agent.update, device, updates)
        if compile_mode is not None:
            try:
                mode = None if compile_mode == "default" else compile_mode
                out["compiled"] = time_update(torch.compile(agent.update, mode=mode), device,
                                              updates)
            except Exception as e:  # a measured option: its failure is a result too
                out["compiled"] = f"{type(e).__name__}: {e}".splitlines()[0]
    except Exception as e:
        out["error"] = f"{type(e).__name__}: {e}".splitlines()[0]
    results.put(out)


def collect(procs: list[Any], results: Any, n: int) -> list[Any]:
    """`n` results, or fewer if processes died without reporting."""
    out: list[Any] = []
    while len(out) < n:
        try:
            out.append(results.get(timeout=1.0))
        except queue.Empty:
            if not any(p.is_alive() for p in procs):
                try:
                    out.append(results.get(timeout=1.0))
                except queue.Empty:
                    break
    for p in procs:
        p.join()
    if len(out) < n:
        codes = ", ".join(str(p.exitcode) for p in procs)
        raise RuntimeError(f"a job process died without reporting (exit codes {codes})")
    return out


def run_jobs(ctx: Any, cores: list[int], n: int, device: str, precision: str, steps: int,
             args: argparse.Namespace) -> tuple[float, float]:
    """(aggregate steps/s, mean steps/s per job) of `n` concurrent jobs, one per core."""
    barrier, results = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=job, args=(cores[i], args.task, device, precision, args.warmup,
                                           steps, barrier, results))
             for i in range(n)]
    for p in procs:
        p.start()
    out = collect(procs, results, n)
    errors = [e for *_, e in out if e is not None]
    if errors:
        raise RuntimeError(errors[0])
    span = max(t1 for _, t1, _, _ in out) - min(t0 for t0, _, _, _ in out)
    per_job = [s / (t1 - t0) for t0, t1, s, _ in out]
    return sum(s for *_, s, _ in out) / span, sum(per_job) / n


def run_update(ctx: Any, core: int, device: str, precision: str, compile_mode: str | None,
               args: argparse.Namespace) -> dict[str, Any]:
    results = ctx.Queue()
    p = ctx.Process(target=update_alone, args=(core, args.task, device, precision, args.warmup,
                                               args.updates, compile_mode, results))
    p.start()
    (out,) = collect([p], results, 1)
    if "error" in out:
        raise RuntimeError(out["error"])
    return out


def parse_jobs(text: str) -> list[int]:
    try:
        jobs = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"--jobs takes counts like 1,2,4,8, got {text!r}"
                                         ) from None
    if not jobs or jobs[0] <= 0:
        raise argparse.ArgumentTypeError(f"--jobs takes positive counts, got {text!r}")
    return jobs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=parse_jobs, default=[1, 2, 4, 8],
                        help="numbers of concurrent GPU jobs (default 1,2,4,8); 1 always runs")
    parser.add_argument("--steps", type=int, default=1000, help="timed steps per GPU job")
    parser.add_argument("--cpu-steps", type=int, default=300, help="timed steps of the CPU job")
    parser.add_argument("--warmup", type=int, default=300,
                        help="uniform-random steps, then as many with updates, before timing")
    parser.add_argument("--updates", type=int, default=200, help="timed updates, update alone")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                        help="of the GPU jobs (the CPU job is fp32)")
    parser.add_argument("--compile", nargs="?", const="default", default=None, metavar="MODE",
                        help="also time the update through torch.compile (MODE: default, "
                        "reduce-overhead, max-autotune, ...)")
    parser.add_argument("--task", default="T3")
    args = parser.parse_args()
    if not torch.cuda.is_available():
        build_note = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        print(f"gpu_throughput: no CUDA device here (torch {torch.__version__}, {build_note}); "
              "nothing measured", file=sys.stderr)
        sys.exit(1)
    for key in THREAD_VARIABLES:  # the workers' pools, as the local executor sets them
        os.environ.setdefault(key, "1")
    ctx = mp.get_context("spawn")  # a fresh CUDA context per process
    cores = sorted(os.sched_getaffinity(0))
    counts = sorted({1, *args.jobs})

    cpu_rate, _ = run_jobs(ctx, cores, 1, "cpu", "fp32", args.cpu_steps, args)
    gpu: dict[int, tuple[float, float]] = {}
    skipped = []
    for n in counts:
        if n > len(cores):
            skipped.append(n)
            continue
        gpu[n] = run_jobs(ctx, cores, n, "cuda", args.precision, args.steps, args)
    cpu_update = run_update(ctx, cores[0], "cpu", "fp32", None, args)
    gpu_update = run_update(ctx, cores[0], "cuda", args.precision, args.compile, args)

    print(f"task {args.task}, paper shapes ({NUM_TASKS} heads, batch 256, 1 update per step), "
          f"{args.steps} timed steps per GPU job ({args.cpu_steps} on the CPU), "
          f"{torch.cuda.get_device_name()}, GPU {args.precision}, one core and 1 thread per job")
    print(f"  CPU job (fp32)                  {cpu_rate:8.1f} steps/s")
    for n, (total, per_job) in gpu.items():
        label = "1 GPU job" if n == 1 else f"{n} GPU jobs, aggregate"
        extra = "" if n == 1 else f"({per_job:.1f} per job)"
        print(f"  {label:<31} {total:8.1f} steps/s {extra:<17} {total / cpu_rate:6.2f}x the "
              "CPU job")
    for n in skipped:
        print(f"  {n} GPU jobs: skipped, this process may use only {len(cores)} core(s)")
    cpu_ms = cpu_update["eager"][0] * 1e3
    print(f"update alone, batch 256:\n  CPU                 wall {cpu_ms:7.2f} ms")
    for variant, label in (("eager", "GPU"), ("compiled", f"GPU torch.compile ({args.compile})")):
        if variant not in gpu_update:
            continue
        value = gpu_update[variant]
        if isinstance(value, str):
            print(f"  {label}: failed: {value}")
            continue
        wall, events = value
        print(f"  {label:<19} wall {wall * 1e3:7.2f} ms, between CUDA events {events * 1e3:7.2f} "
              f"ms   {cpu_ms / (wall * 1e3):6.2f}x the CPU update")
    best = max(gpu, key=lambda n: gpu[n][0])
    print(f"speed-up over one CPU job: one GPU job {gpu[1][0] / cpu_rate:.2f}x, "
          f"{best} GPU job(s) sharing the GPU {gpu[best][0] / cpu_rate:.2f}x (aggregate)")


if __name__ == "__main__":
    main()
