"""The published results reproduce: a job of `results/` rerun from scratch on today's code
gives the stored numbers exactly, on the kind of machine that made them; and the published
jobs agree with each other wherever determinism says they must.

The reruns are not in CI (a job at the published scale takes 20–60 minutes of one core); run
them with

    MUJOCO_GL=egl python -m pytest -m published tests/test_published.py
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from collections import defaultdict
from contextlib import closing
from pathlib import Path

import pytest

from lrlbench.db.connection import read_only_uri
from lrlbench.db.provenance import cpu_model
from lrlbench.methods import registry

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
    with closing(sqlite3.connect(read_only_uri(db), uri=True)) as conn:
        rows = conn.execute(NUMBERS, (experiment, *job)).fetchall()
        cpu = conn.execute(CPU, (experiment, *job)).fetchone()
    return rows, cpu[0] if cpu else None


@pytest.mark.published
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


# Each adds to SAC only what past tasks give it (their replay, a penalty or projection towards
# them, a clone of the policy that learned them), so while it trains its first task it is SAC.
# Not CLOS (orthogonal layers), APD (decomposed weights), PackNet (prunes when the first task
# ends), Oracle (a network per task, built up front), Multitask or the reference (other heads).
FIRST_TASK_IS_SAC = ("sac", "er", "l2", "ewc", "mas", "agem", "gem", "clonex")
FIRST_TASK = ("select e.kind, e.eval_task_id, e.global_step, e.mean_return, e.std_return, "
              "e.success_rate, e.n_episodes from evaluations e where e.job_id = ? and "
              "e.trained_task_index = 0 order by e.kind, e.global_step, e.eval_task_index")
FINISHED = ("select j.id, j.method, x.config_json, j.experiment_id, j.order_id, j.seed, "
            "(select a.cpu from attempts a where a.job_id = j.id order by a.attempt desc limit 1) "
            "from jobs j join experiments x on x.id = j.experiment_id where j.state = 'done' "
            "order by j.id")


def test_jobs_that_train_their_first_task_as_sac_store_the_same_numbers_for_it() -> None:
    """On one CPU model, one seed and one order, every such job at its method's default
    settings stores SAC's evaluations up to the end of its first task, bit for bit, whichever
    commit, machine and attempts computed them: a resume that was not exact, or a method that
    changed its first task, breaks this."""
    assert set(FIRST_TASK_IS_SAC) <= set(registry.available())
    compared = 0
    for db in sorted(RESULTS.glob("*.sqlite")):
        with closing(sqlite3.connect(read_only_uri(db), uri=True)) as conn:
            groups: dict[tuple, dict[str, list[tuple]]] = defaultdict(dict)
            for job_id, method, config, *key in conn.execute(FINISHED):
                # with options of its own (the authors' variants) a method may differ from SAC
                options = json.loads(config)["method_options"]
                if method not in FIRST_TASK_IS_SAC or method in options:
                    continue
                groups[tuple(key)][f"{method} (job {job_id})"] = conn.execute(
                    FIRST_TASK, (job_id,)).fetchall()
        for key, jobs in groups.items():
            (first, rows), *others = jobs.items()
            assert rows, f"{db.name}: {first} stored no evaluation of its first task"
            for other, other_rows in others:
                assert other_rows == rows, f"{db.name} {key}: {other} differs from {first}"
                compared += 1
    assert compared >= 20, f"only {compared} pairs of published jobs share a first task"
