"""The published results reproduce: one job of `results/` rerun from scratch on today's code
gives the stored numbers exactly, on the kind of machine that made them.

Not in CI (a job at the published scale takes ~20 minutes of one core); run it with

    MUJOCO_GL=egl python -m pytest -m published tests/test_published.py
"""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from lrlbench.db.provenance import cpu_model

pytestmark = pytest.mark.published

RESULTS = Path(__file__).parents[1] / "results"
# results/README.md gives the command that made this database; the rerun is that command
# restricted to one (task, seed).
PUBLISHED = RESULTS / "reference-paper.sqlite"
JOB = ("reference", "T1", 0)
RERUN = ["run", "--algo", "reference", "--preset", "paper", "--seeds", "1", "--tasks", "T1",
         "--workers", "1", "--set", "runner.n_eval_episodes=10", "--precision", "fp32",
         "--experiment", "rerun"]
NUMBERS = ("select e.kind, e.trained_task_index, e.eval_task_id, e.global_step, e.mean_return, "
           "e.std_return, e.success_rate, e.n_episodes from evaluations e join jobs j on "
           "j.id = e.job_id where j.method = ? and j.order_id = ? and j.seed = ? "
           "order by e.kind, e.global_step, e.eval_task_index")


def stored(db: Path) -> tuple[list[tuple], str | None]:
    """The job's evaluations, and the CPU of the attempt that finished it."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
        rows = conn.execute(NUMBERS, JOB).fetchall()
        cpu = conn.execute("select a.cpu from attempts a join jobs j on j.id = a.job_id "
                           "where j.method = ? and j.order_id = ? and j.seed = ? "
                           "and j.state = 'done' order by a.attempt desc", JOB).fetchone()
    return rows, cpu[0] if cpu else None


def test_a_published_reference_job_reruns_to_its_stored_numbers(tmp_path: Path) -> None:
    published, cpu = stored(PUBLISHED)
    assert published, f"{PUBLISHED} has no finished job {JOB}"
    if cpu != cpu_model():
        pytest.skip(f"the job was computed on {cpu!r}; floating point kernels differ on "
                    f"{cpu_model()!r}")
    db = tmp_path / "rerun.sqlite"
    done = subprocess.run([sys.executable, "-m", "lrlbench", *RERUN, "--db", str(db)],
                          capture_output=True, text=True, timeout=3 * 3600)
    assert done.returncode == 0, done.stderr
    rerun, _ = stored(db)
    assert rerun == published
