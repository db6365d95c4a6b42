"""`lrlbench run / resume / status` end to end, in real worker processes on a real database."""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    KILLABLE_JOB,
    execute,
    final_matrices,
    interrupted_run,
    lrlbench,
    mid_task_worker,
    rows,
)

from lrlbench.runner.checkpoint import load

SMOKE = ["--preset", "smoke", "--workers", "1"]


@pytest.mark.slow
def test_run_stores_every_evaluation_once_and_rerun_adds_nothing(tmp_path, db_url):
    db = db_url  # a SQLite file, then a PostgreSQL database
    result = lrlbench("run", "--algo", "sac", "--algo", "random", "--orders", "2",
                      "--db", db, *SMOKE, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    jobs = rows(db, "select id, state, attempt from jobs")
    assert len(jobs) == 4 and {s for _, s, _ in jobs} == {"done"}
    assert {a for _, _, a in jobs} == {1}  # no job ran twice
    k = 2
    for job_id, _, _ in jobs:
        kinds = dict(rows(db, f"select kind, count(*) from evaluations where job_id={job_id} "
                              "group by kind"))
        assert kinds["final"] == k * k and kinds["initial"] == k
    sac_periodic = rows(db, "select count(*) from evaluations e join jobs j on e.job_id=j.id "
                            "where j.method='sac' and e.kind='periodic'")[0][0]
    assert sac_periodic == 2 * k * k  # one mid-task evaluation of every task, per task, per job
    before = rows(db, "select count(*) from evaluations")[0][0]
    again = lrlbench("run", "--algo", "sac", "--algo", "random", "--orders", "2",
                     "--db", db, *SMOKE, cwd=tmp_path)
    assert again.returncode == 0 and "0 new job(s)" in again.stdout
    assert "nothing to do" in again.stdout
    assert rows(db, "select count(*) from evaluations")[0][0] == before
    status = lrlbench("status", "--db", str(db))
    assert status.returncode == 0 and "done" in status.stdout and "random" in status.stdout
    report = lrlbench("report", "--table", "--format", "csv", "--db", str(db))
    assert report.returncode == 0, report.stderr
    assert {"sac", "random"} <= {line.split(",")[1] for line in report.stdout.splitlines()}


@pytest.mark.slow
def test_sigkilled_worker_resumes_to_the_identical_p_matrix(tmp_path, db_url, uninterrupted):
    args = (*KILLABLE_JOB, "--workers", "1")
    reference = uninterrupted(*args)

    db = db_url  # a SQLite file, then a PostgreSQL database
    proc = subprocess.Popen([sys.executable, "-m", "lrlbench", "run", *args, "--db", db],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path)
    worker_pid = mid_task_worker(db, proc)
    os.kill(worker_pid, signal.SIGKILL)
    proc.communicate(timeout=60)
    state = rows(db, "select state, step from jobs")[0]
    assert state[0] == "running" and 0 < state[1] < 2 * 640  # killed mid-run

    resumed = lrlbench("resume", "--db", db, "--workers", "1", "--lease-seconds", "2",
                       cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert rows(db, "select state, attempt from jobs") == [("done", 2)]
    (key, p), = final_matrices(db).items()
    np.testing.assert_array_equal(p, final_matrices(reference)[key])
    # Every evaluation exactly once, with the values of the uninterrupted run.
    query = ("select kind, trained_task_index, eval_task_index, global_step, mean_return "
             "from evaluations order by 1, 2, 3, 4")
    assert rows(db, query) == rows(reference, query)


ROWS = {"evaluations": "select kind, trained_task_index, eval_task_index, global_step, "
                       "mean_return, std_return, success_rate from evaluations "
                       "order by 1, 2, 3, 4",
        "train_log": "select global_step, task_index, metrics_json from train_log order by 1",
        "policy_drift": "select task_index, kl, action_distance from policy_drift order by 1"}


@pytest.mark.slow
@pytest.mark.parametrize("from_scratch", [False, True])
def test_a_resume_keeps_no_row_an_earlier_attempt_stored_past_its_start(tmp_path, db_url,
                                                                         from_scratch,
                                                                         uninterrupted):
    """A job resumed on another machine or MuJoCo build computes another continuation: what
    the killed attempt stored past the checkpoint (from scratch: everything) must not survive
    beside it. Rows altered in place stand for that other machine's numbers."""
    # a checkpoint at step 320 of the first task, evaluations every 40 steps after it
    args = (*KILLABLE_JOB, "--workers", "1", "--set", "runner.eval_every=40",
            "--set", "runner.checkpoint_every=320")
    reference = uninterrupted(*args)
    proc = subprocess.Popen([sys.executable, "-m", "lrlbench", "run", *args, "--db", db_url],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path)
    deadline = time.time() + 180
    while time.time() < deadline and proc.poll() is None:
        try:
            found = rows(db_url, "select j.worker from jobs j join evaluations e on "
                                 "e.job_id = j.id where j.checkpoint is not null and "
                                 "e.global_step >= 400 and e.global_step < 640")
        except Exception:  # the database or its tables do not exist yet
            found = []
        if found:
            break
        time.sleep(0.05)
    assert found, "the job never got past its mid-task checkpoint"
    os.kill(int(found[0][0].rsplit(":", 1)[1]), signal.SIGKILL)
    proc.communicate(timeout=60)
    (checkpoint,), = rows(db_url, "select checkpoint from jobs")
    start = -1
    if from_scratch:
        Path(checkpoint).unlink()
    else:
        start = load(Path(checkpoint))["agent"]["env_steps"]
    altered = rows(db_url, f"select count(*) from evaluations where global_step > {start}")
    assert altered[0][0] > 0  # the killed attempt had stored rows past the checkpoint
    execute(db_url, f"update evaluations set mean_return = mean_return + 1e6 "
                    f"where global_step > {start}",
            f"update train_log set metrics_json = '{{}}' where global_step > {start}")

    resumed = lrlbench("resume", "--db", db_url, "--workers", "1", "--lease-seconds", "2",
                       cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    for query in ROWS.values():
        assert rows(db_url, query) == rows(reference, query)
    resumed_from = rows(db_url, "select checkpoint from attempts where attempt = 2")[0][0]
    assert (resumed_from is None) == from_scratch  # the attempt records where it really began


@pytest.mark.slow
def test_four_workers_share_one_sqlite_file(tmp_path):
    db = tmp_path / "runs.sqlite"
    result = lrlbench("run", "--algo", "sac", "--algo", "random", "--seeds", "4",
                      "--preset", "smoke", "--workers", "4", "--db", str(db))
    assert result.returncode == 0, result.stderr
    assert "locked" not in result.stderr + result.stdout
    jobs = rows(db, "select state, attempt from jobs")
    assert len(jobs) == 8 and all(j == ("done", 1) for j in jobs)
    workers = rows(db, "select count(distinct worker) from jobs")[0][0]
    assert workers >= 2


@pytest.mark.parametrize("driver_sigterm", [False, True], ids=["ctrl-c", "sigterm-to-driver"])
def test_ctrl_c_checkpoints_and_resume_finishes(tmp_path, driver_sigterm):
    """Ctrl-C, or SIGTERM to the driver alone (`timeout`, systemd, a batch scheduler), stops
    the workers at a checkpoint; exit 130, and resume finishes the job exactly."""
    db = tmp_path / "runs.sqlite"
    code, out = interrupted_run(db, "--workers", "1", "--steps-per-task", "3000",
                                driver_sigterm=driver_sigterm)
    assert code == 130
    assert "lrlbench resume --experiment" in out
    state, checkpoint, stopped_at = rows(db, "select state, checkpoint, step from jobs")[0]
    assert state == "pending" and checkpoint and Path(checkpoint).exists()
    resumed = lrlbench("resume", "--db", str(db), "--workers", "1")
    assert resumed.returncode == 0, resumed.stderr
    assert rows(db, "select state from jobs") == [("done",)]
    assert rows(db, "select count(*) from evaluations where kind='final'") == [(4,)]
    # Each attempt counts the steps it took: the stop checkpointed at an episode's end and the
    # resume took over there, so the two add up to the job's steps exactly.
    (steps,), = rows(db, "select step from jobs")
    attempts = rows(db, "select env_steps, wall_s from attempts order by attempt")
    assert len(attempts) == 2 and 0 < attempts[1][0] < steps
    assert sum(n for n, _ in attempts) == steps
    assert stopped_at == attempts[0][0]  # the pending job showed where it resumed, not a heartbeat
    table = lrlbench("report", "--table", "--format", "csv", "--db", str(db))
    assert table.returncode == 0, table.stderr
    (sac,) = csv.DictReader(io.StringIO(table.stdout))
    assert float(sac["steps_per_s"]) == pytest.approx(steps / sum(w for _, w in attempts), abs=0.01)


def test_no_new_jobs_after_leaves_the_grid_pending_exit_6_and_resume_finishes(tmp_path):
    db = tmp_path / "runs.sqlite"
    drained = lrlbench("run", "--algo", "random", "--orders", "2", *SMOKE, "--db", str(db),
                       "--no-new-jobs-after", "0s")
    assert drained.returncode == 6, drained.stdout + drained.stderr
    assert "drained" in drained.stdout and "lrlbench resume --experiment" in drained.stdout
    assert rows(db, "select state, attempt from jobs") == [("pending", 0)] * 2
    assert rows(db, "select count(*) from evaluations") == [(0,)]
    resumed = lrlbench("resume", "--db", str(db), "--no-new-jobs-after", "1h")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert rows(db, "select state, attempt from jobs") == [("done", 1)] * 2


def test_resume_algo_runs_only_that_methods_jobs(tmp_path):
    db = tmp_path / "runs.sqlite"
    registered = lrlbench("run", "--algo", "sac", "--algo", "random", *SMOKE, "--db", str(db),
                          "--no-new-jobs-after", "0s")  # the grid stored, nothing run
    assert registered.returncode == 6, registered.stdout + registered.stderr
    unknown = lrlbench("resume", "--db", str(db), "--algo", "ewc")
    assert unknown.returncode == 2
    (line,) = unknown.stderr.strip().splitlines()
    assert line.endswith("has no jobs of method 'ewc'; its methods: sac, random"), line
    resumed = lrlbench("resume", "--db", str(db), "--algo", "random")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr  # its jobs are all done
    assert rows(db, "select method, state from jobs order by id") == [
        ("sac", "pending"), ("random", "done")]
    again = lrlbench("resume", "--db", str(db), "--algo", "random")
    assert again.returncode == 0 and "every job of random here has finished" in again.stdout


@pytest.mark.slow
def test_sigusr1_lets_the_running_job_finish_and_starts_no_other(tmp_path):
    db = tmp_path / "runs.sqlite"
    proc = subprocess.Popen([sys.executable, "-m", "lrlbench", "run", "--algo", "sac",
                             "--orders", "2", *SMOKE, "--steps-per-task", "640",
                             "--db", str(db)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mid_task_worker(db, proc)  # the first job is past a mid-task checkpoint
    proc.send_signal(signal.SIGUSR1)  # to the driver alone, as `kill -USR1 PID` does
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 6, out + err
    assert "draining (SIGUSR1)" in out
    states = rows(db, "select state, attempt from jobs order by id")
    assert states == [("done", 1), ("pending", 0)]  # finished, not checkpointed and stopped


def test_a_worker_killed_during_a_drain_makes_the_run_incomplete_not_drained(tmp_path):
    """The OOM killer during a drain: the job it held is unfinished, which exit 4 says (6
    would tell a batch script that the started jobs finished)."""
    db = tmp_path / "runs.sqlite"
    proc = subprocess.Popen([sys.executable, "-m", "lrlbench", "run", "--algo", "sac",
                             "--orders", "2", *SMOKE, "--steps-per-task", "640",
                             "--db", str(db)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    worker = mid_task_worker(db, proc)
    proc.send_signal(signal.SIGUSR1)
    os.kill(worker, signal.SIGKILL)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 4, out + err
    assert "incomplete" in out and "drained" not in out
    assert rows(db, "select state from jobs order by id") == [("running",), ("pending",)]


@pytest.mark.parametrize(("args", "message"), [
    (["--algo", "ewk"], "unknown method 'ewk'; valid: all, "),
    (["--algo", "sac", "--no-new-jobs-after", "90"],
     "--no-new-jobs-after '90': give a duration with units, e.g. 90m"),
    (["--algo", "sac", "--tasks", "T0,T42"], "unknown task 'T42'; valid: T0"),
    (["--algo", "sac", "--order", "T3,T3"], "repeats task 'T3'"),
    (["--algo", "sac", "--order", ","], "--order ',' names no task; give task ids"),
    (["--algo", "sac", "--tasks", ""], "--tasks '' names no task; give task ids"),
    (["--algo", "sac", "--order", "T3,T1", "--orders", "2"], "--order is the one order"),
    (["--algo", "sac", "--order", "T3,T1", "--tasks", "T1,T3"], "--order is the one order"),
    (["--algo", "sac", "--set", "sac.batch_size"], "malformed --set 'sac.batch_size'"),
    (["--algo", "sac", "--set", "sac.batch_size=-3"], "batch_size"),
    (["--algo", "sac", "--set", "ewc.lamb=3"], "method 'ewc' has no option 'lamb'"),
    (["--algo", "sac", "--orders", "4"], "--orders 4 is out of range; the suite has 3"),
    (["--algo", "sac", "--steps-per-task", "0"], "--steps-per-task must be > 0, got 0"),
    (["--algo", "sac", "--preset", "huge"], "unknown preset 'huge'; valid: paper, quick, smoke"),
    (["--algo", "sac", "--settings-from", "authors"],
     "unknown --settings-from preset 'authors'; valid: paper, quick, smoke"),
    (["--algo", "sac", "--executor", "slurm"], "unknown executor 'slurm'; valid: local, ray"),
    (["--algo", "sac", "--ray-address", "auto"], "--ray-address needs --executor ray"),
    (["--algo", "sac", "--cpus-per-job", "0"], "--cpus-per-job must be > 0, got 0"),
    (["--algo", "sac", "--executor", "ray", "--ray-address", "127.0.0.1:1"],
     "cannot connect to the Ray cluster at '127.0.0.1:1'"),
])
def test_bad_run_input_is_one_line_exit_2_and_stores_nothing(tmp_path, args, message):
    db = tmp_path / "runs.sqlite"
    result = lrlbench("run", *args, "--db", str(db), "--preset", "smoke") \
        if "--preset" not in args else lrlbench("run", *args, "--db", str(db))
    assert result.returncode == 2, result.stdout + result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines
    assert not db.exists()


def test_bad_database_files_are_refused_unchanged(tmp_path):
    foreign = tmp_path / "notes.sqlite"
    foreign.write_text("these are my notes, not a database\n")
    result = lrlbench("run", "--algo", "sac", *SMOKE, "--db", str(foreign))
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert foreign.read_text() == "these are my notes, not a database\n"
    unwritable = lrlbench("run", "--algo", "sac", *SMOKE, "--db", "/proc/nope/runs.sqlite")
    assert unwritable.returncode == 2 and "/proc/nope" in unwritable.stderr


def test_resume_errors(tmp_path):
    db = tmp_path / "runs.sqlite"
    missing = lrlbench("resume", "--db", str(db))
    assert missing.returncode == 2 and "no database at" in missing.stderr and not db.exists()
    assert lrlbench("run", "--algo", "random", *SMOKE, "--db", str(db)).returncode == 0
    unknown = lrlbench("resume", "--experiment", "nope", "--db", str(db))
    assert unknown.returncode == 2 and "nope" in unknown.stderr and "smoke-" in unknown.stderr


@pytest.mark.slow
def test_corrupted_checkpoint_is_refused_and_left_alone(tmp_path):
    db = tmp_path / "runs.sqlite"
    interrupted_run(db, "--workers", "1", "--steps-per-task", "2000")
    (checkpoint,), = rows(db, "select checkpoint from jobs")
    Path(checkpoint).write_bytes(b"garbage")
    before = rows(db, "select * from evaluations")
    result = lrlbench("resume", "--db", str(db))
    assert result.returncode == 2 and "corrupted" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert Path(checkpoint).read_bytes() == b"garbage"
    assert rows(db, "select * from evaluations") == before


@pytest.mark.slow
def test_readme_main_command_works_in_a_fresh_directory(tmp_path):
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    setup = [line for line in readme.splitlines() if line.startswith("pip install -e '.[cpu]'")]
    assert len(setup) == 1
    command = setup[0].split("&&", 1)[1].split()
    assert command[:2] == ["lrlbench", "run"]
    result = lrlbench(*command[1:], cwd=tmp_path, timeout=900)
    assert result.returncode == 0, result.stderr
    states = rows(tmp_path / "runs.sqlite", "select method, state from jobs")
    assert {state for _, state in states} == {"done"}
    # Every shipped method: the paper's ten, the newer ones and the two references.
    assert {method for method, _ in states} == {
        "oracle", "random", "sac", "l2", "ewc", "agem", "gem", "er", "clos", "apd", "mas",
        "packnet", "clonex", "multitask", "reference"}


def test_resume_refuses_a_changed_suite_unless_forced(tmp_path):
    suite = tmp_path / "mine.toml"
    shipped = (Path(__file__).parents[1] / "tasks" / "dclaw10.toml").read_text()
    suite.write_text(shipped)
    db = tmp_path / "runs.sqlite"
    interrupted_run(db, "--workers", "1", "--steps-per-task", "4000", "--suite", str(suite))
    suite.write_text(shipped.replace("bonus_big = 50.0", "bonus_big = 40.0"))
    before = rows(db, "select * from evaluations")
    refused = lrlbench("resume", "--db", str(db))
    assert refused.returncode == 2 and "changed since it started" in refused.stderr
    assert "--force" in refused.stderr and rows(db, "select * from evaluations") == before
    assert rows(db, "select state from jobs") == [("pending",)]


def _report_env(queue) -> None:
    queue.put({k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")})


def test_local_workers_get_thread_pools_of_their_share(monkeypatch):
    """Workers spawned by the local pool see OpenMP/BLAS sized to --cpus-per-job (a BLAS pool
    per core in each of two workers costs ~9 % of training speed); a user's value wins."""
    import multiprocessing as mp

    from lrlbench.runner.executor import thread_limits

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    with thread_limits(2):
        proc = ctx.Process(target=_report_env, args=(queue,))
        proc.start()
    assert queue.get(timeout=60) == {"OMP_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "3"}
    proc.join(timeout=30)
    assert "OMP_NUM_THREADS" not in os.environ  # the parent's environment is restored


def test_settings_from_takes_another_presets_settings_onto_this_protocol(tmp_path):
    """`--preset smoke --settings-from paper-code`: smoke's steps and evaluations, the authors'
    SAC and method settings, stored as the experiment's protocol (drained before any job)."""
    db = tmp_path / "runs.sqlite"
    result = lrlbench("run", "--algo", "gem", "--preset", "smoke", "--settings-from",
                      "paper-code", "--no-new-jobs-after", "0s", "--db", str(db))
    assert result.returncode == 6, result.stdout + result.stderr
    (config,), = rows(db, "select config_json from experiments")
    stored = json.loads(config)
    assert stored["sac"]["steps_per_task"] == 160 and stored["n_eval_episodes"] == 1
    assert stored["sac"]["init"] == "xavier" and stored["sac"]["batch_size"] == 32
    assert stored["method_options"]["gem"]["reference"] == "buffer"
