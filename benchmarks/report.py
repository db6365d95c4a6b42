"""Time `lrlbench report` at the paper's scale: every table and figure from a database of
100 finished jobs (10 methods × 3 orders × 3–4 seeds, K = 10) and 30 reference runs (10 tasks ×
3 seeds, one task each), so Table 1 computes Continual World's FT and P_best from every
periodic evaluation.

Each job holds what a worker writes with the paper preset: 10 initial, 10 × 10 final and
160 periodic evaluation points (16 per task) × 10 tasks = 1,600 periodic rows, so 1,710
rows a job and 171,000 in all. Each case calls the `report` command function in-process, as
the CLI does (database read, computation, rendering, file written); imports are paid once
before timing (torch via the method registry, matplotlib) and reported apart. Prints the
median of `--repeats` runs per case, the slowest last; the target is < 3 s each.

    python benchmarks/report.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import io
import statistics
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from lrlbench.db import EvalRow, JobSpec, Provenance, Store

METHODS = ("oracle", "random", "sac", "l2", "ewc", "agem", "gem", "er", "clos", "apd")
ORDERS = {"forward": [f"T{n}" for n in range(10)],
          "reverse": [f"T{n}" for n in reversed(range(10))],
          "shuffled": ["T3", "T1", "T7", "T4", "T2", "T0", "T8", "T9", "T5", "T6"]}
SEEDS = {"forward": 4, "reverse": 3, "shuffled": 3}  # 10 jobs per method
STEPS, EVAL_EVERY = 85_000, 5_000  # 16 periodic evaluations per task
TARGET_S = 3.0


def build(path: Path) -> tuple[str, int]:
    """The database, written through the Store as workers do (one batch per job)."""
    url = f"sqlite:///{path}"
    store = Store(url, clock=lambda: datetime(2025, 1, 1, tzinfo=UTC))
    store.init_schema()
    exp = store.get_or_create_experiment(
        "bench", {"sac": {"steps_per_task": STEPS}, "eval_every": EVAL_EVERY},
        provenance=Provenance(None, False, {}, "bench"))
    rng = np.random.default_rng(0)
    rows = 0
    for method in METHODS:
        for order_id, order in ORDERS.items():
            for seed in range(SEEDS[order_id]):
                store.add_jobs(exp, [JobSpec(method, order_id, tuple(order), seed)])
                job = store.claim_job(exp, "bench", 600.0)
                assert job is not None
                batch = _job_rows(order, rng)
                assert store.write_evaluations(job.id, job.attempt, batch)
                assert store.finish_job(job.id, job.attempt)
                rows += len(batch)
    for task in ORDERS["forward"]:
        for seed in range(3):
            store.add_jobs(exp, [JobSpec("reference", task, (task,), seed)])
            job = store.claim_job(exp, "bench", 600.0)
            assert job is not None
            batch = _job_rows([task], rng)
            assert store.write_evaluations(job.id, job.attempt, batch)
            assert store.finish_job(job.id, job.attempt)
            rows += len(batch)
    store.close()
    return url, rows


def _job_rows(order: list[str], rng: np.random.Generator) -> list[EvalRow]:
    k = len(order)

    def evaluate(kind: str, i: int, step: int) -> list[EvalRow]:
        returns = rng.normal(0, 800, k)
        return [EvalRow(kind, i, j, order[j], step, float(returns[j]), 50.0,
                        float(rng.random()), 5) for j in range(k)]

    out = evaluate("initial", -1, 0)
    for i in range(k):
        for step in range(i * STEPS + EVAL_EVERY, (i + 1) * STEPS, EVAL_EVERY):
            out += evaluate("periodic", i, step)
        out += evaluate("final", i, (i + 1) * STEPS)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        url, rows = build(Path(tmp) / "runs.sqlite")
        print(f"database: 100 jobs and 30 reference runs, {rows:,} evaluation rows, built in "
              f"{time.perf_counter() - t0:.1f} s")

        t0 = time.perf_counter()
        for module in ("lrlbench.report.figures", "lrlbench.report.tables"):
            importlib.import_module(module)
        from lrlbench.cli.report import report
        from lrlbench.methods.registry import available

        available()
        print(f"imports (registry with torch, pandas, matplotlib): "
              f"{time.perf_counter() - t0:.1f} s, once per process")

        out = Path(tmp)
        cases = {
            "table (rich)": dict(table=True, out=out / "table.txt"),
            "table (csv)": dict(table=True, fmt="csv", out=out / "table.csv"),
            "table (latex)": dict(table=True, fmt="latex", out=out / "table.tex"),
            "table vs paper": dict(table=True, against="paper", out=out / "paper.txt"),
            "table vs db": dict(table=True, against=url, fmt="csv", out=out / "vs.csv"),
            "learning": dict(learning=True, out=out / "learning.txt"),
            "forgetting": dict(forgetting=True, fmt="md", out=out / "forgetting.md"),
            "fig learning": dict(fig="learning", out=out / "learning.png"),
            "fig 2": dict(fig="2", out=out / "fig2.png"),
            "fig 3": dict(fig="3", out=out / "fig3.png"),
            "fig 4": dict(fig="4", out=out / "fig4.png"),
            "matrix": dict(fig="matrix", out=out / "matrix.png"),
        }
        timings = {}
        for name, kwargs in cases.items():
            samples = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                with contextlib.redirect_stdout(io.StringIO()):
                    report(db=url, **kwargs)
                samples.append(time.perf_counter() - t0)
            timings[name] = statistics.median(samples)
            assert kwargs["out"].stat().st_size > 0

    print(f"{'case':<16}{'median s':>10}")
    for name, seconds in sorted(timings.items(), key=lambda item: item[1]):
        print(f"{name:<16}{seconds:>10.2f}")
    worst = max(timings, key=timings.__getitem__)
    verdict = "ok" if timings[worst] < TARGET_S else "over target"
    print(f"slowest: {worst} {timings[worst]:.2f} s (target < {TARGET_S:.0f} s: {verdict})")


if __name__ == "__main__":
    main()
