"""The published results reproduce: a job of `results/` rerun from scratch on today's code
gives the stored numbers exactly, on the kind of machine that made them.

Not in CI (a job at the published scale takes 20–60 minutes of one core); run it with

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
NUMBERS = ("select e.kind, e.trained_task_index, e.eval_task_id, e.global_step, e.mean_return, "
           "e.std_return, e.success_rate, e.n_episodes from evaluations e join jobs j on "
           "j.id = e.job_id join experiments x on x.id = j.experiment_id where x.name = ? and "
           "j.method = ? and j.order_id = ? and j.seed = ? and j.state = 'done' "
           "order by e.kind, e.global_step, e.trained_task_index, e.eval_task_index")
CPU = ("select a.cpu from attempts a join jobs j on j.id = a.job_id join experiments x on "
       "x.id = j.experiment_id where x.name = ? and j.method = ? and j.order_id = ? and "
       "j.seed = ? and j.state = 'done' order by a.attempt desc")

# (database, experiment, (method, order id, seed), the command that made it restricted to
# that job: results/README.md gives each database's command).
PUBLISHED = [
    pytest.param(RESULTS / "reference-paper.sqlite", "reference-paper", ("reference", "T1", 0),
                 ["run", "--algo", "reference", "--preset", "paper", "--seeds", "1",
                  "--tasks", "T1", "--set", "runner.n_eval_episodes=10",
                  # made before the paper preset's 57 final episodes (the same numbers as unset)
                  "--set", "runner.n_final_episodes=10"], id="reference-T1-0"),
    pytest.param(RESULTS / "quick.sqlite", "quick", ("sac", "forward", 0),
                 ["run", "--algo", "sac", "--preset", "quick", "--seeds", "1"],
                 id="quick-sac-forward-0"),
    # made on the AMD EPYC machine (the two above on the Intel one): each kind can check
    pytest.param(RESULTS / "quick.sqlite", "quick", ("reference", "T1", 0),
                 ["run", "--algo", "reference", "--preset", "quick", "--seeds", "1",
                  "--tasks", "T1"], id="quick-reference-T1-0"),
]


def stored(db: Path, experiment: str, job: tuple[str, str, int]
           ) -> tuple[list[tuple], str | None]:
    """The job's evaluations, and the CPU of the attempt that finished it."""
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as conn:
        rows = conn.execute(NUMBERS, (experiment, *job)).fetchall()
        cpu = conn.execute(CPU, (experiment, *job)).fetchone()
    return rows, cpu[0] if cpu else None


@pytest.mark.parametrize(("db", "experiment", "job", "command"), PUBLISHED)
def test_a_published_job_reruns_to_its_stored_numbers(
        tmp_path: Path, db: Path, experiment: str, job: tuple[str, str, int],
        command: list[str]) -> None:
    published, cpu = stored(db, experiment, job)
    assert published, f"{db} has no finished job {job} in experiment {experiment!r}"
    if cpu != cpu_model():
        pytest.skip(f"the job was computed on {cpu!r}; floating point kernels differ on "
                    f"{cpu_model()!r}")
    rerun_db = tmp_path / "rerun.sqlite"
    done = subprocess.run([sys.executable, "-m", "lrlbench", *command, "--workers", "1",
                           "--precision", "fp32", "--experiment", experiment,
                           "--db", str(rerun_db)],
                          capture_output=True, text=True, timeout=3 * 3600)
    assert done.returncode == 0, done.stderr
    rerun, _ = stored(rerun_db, experiment, job)
    assert rerun == published
