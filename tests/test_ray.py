"""`lrlbench run --executor ray` on a real local Ray cluster: the same numbers as the local
pool, a killed Ray worker's job finished exactly once, and a cluster SQLite cannot serve
refused before anything is written."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import ray
from conftest import KILLABLE_JOB, final_matrices, interrupted_run, lrlbench, mid_task_worker, rows

SMOKE = ["--preset", "smoke"]
EVALUATIONS = ("select method, kind, trained_task_index, eval_task_index, global_step, "
               "mean_return from evaluations e join jobs j on j.id = e.job_id "
               "order by 1, 2, 3, 4, 5")


@pytest.fixture(scope="module")
def ray_address() -> Iterator[str]:
    """One local Ray cluster with 2 CPUs for the module; `lrlbench run` joins it as a driver."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray.get_runtime_context().gcs_address
    ray.shutdown()


def test_ray_run_stores_the_same_p_matrices_as_the_local_pool(tmp_path: Path,
                                                               ray_address: str) -> None:
    grid = ["--algo", "sac", "--algo", "er", *SMOKE]
    local, on_ray = tmp_path / "local.sqlite", tmp_path / "ray.sqlite"
    result = lrlbench("run", *grid, "--workers", "2", "--db", str(local))
    assert result.returncode == 0, result.stderr
    result = lrlbench("run", *grid, "--executor", "ray", "--ray-address", ray_address,
                      "--db", str(on_ray))
    assert result.returncode == 0, result.stderr
    assert rows(on_ray, "select method, state, attempt from jobs order by method") == [
        ("er", "done", 1), ("sac", "done", 1)]
    expected, got = final_matrices(local), final_matrices(on_ray)
    assert expected.keys() == got.keys()
    for key in expected:
        np.testing.assert_array_equal(got[key], expected[key])
    assert rows(on_ray, EVALUATIONS) == rows(local, EVALUATIONS)
    again = lrlbench("run", *grid, "--executor", "ray", "--ray-address", ray_address,
                     "--db", str(on_ray))
    assert again.returncode == 0 and "nothing to do" in again.stdout


def test_killed_ray_worker_job_finishes_once_with_the_same_numbers(
        tmp_path: Path, ray_address: str, uninterrupted: Callable[..., Path]) -> None:
    reference = uninterrupted(*KILLABLE_JOB, "--workers", "1")  # the job on the local pool

    db = tmp_path / "ray.sqlite"
    driver = subprocess.Popen([sys.executable, "-m", "lrlbench", "run", *KILLABLE_JOB,
                               "--executor", "ray", "--ray-address", ray_address,
                               "--db", str(db)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    worker_pid = mid_task_worker(db, driver)
    os.kill(worker_pid, signal.SIGKILL)  # the Ray worker process running the job
    _, err = driver.communicate(timeout=240)
    assert driver.returncode == 0, err

    assert rows(db, "select state, attempt from jobs") == [("done", 2)]
    attempts = rows(db, "select attempt, worker, checkpoint is not null from attempts "
                        "order by attempt")
    assert [(a, resumed) for a, _, resumed in attempts] == [(1, 0), (2, 1)]
    assert attempts[0][1] != attempts[1][1]  # Ray retried the task in a new worker process
    (key, p), = final_matrices(db).items()
    np.testing.assert_array_equal(p, final_matrices(reference)[key])
    assert rows(db, EVALUATIONS) == rows(reference, EVALUATIONS)  # each row once, same values


MULTI_NODE = textwrap.dedent("""
    import sys
    from ray.cluster_utils import Cluster
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1,
                                                           "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    print(cluster.address, flush=True)
    sys.stdin.read()  # until the test closes stdin
    cluster.shutdown()
""")


def test_sqlite_refused_on_a_multi_node_cluster_before_anything_is_written(tmp_path: Path
                                                                           ) -> None:
    cluster = subprocess.Popen([sys.executable, "-c", MULTI_NODE], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert cluster.stdout is not None
        address = cluster.stdout.readline().strip()
        assert address, "the two-node cluster did not start"
        db = tmp_path / "runs.sqlite"
        result = lrlbench("run", "--algo", "sac", *SMOKE, "--executor", "ray",
                          "--ray-address", address, "--db", str(db))
        assert result.returncode == 2
        message = result.stderr.strip().splitlines()[-1]
        assert "has 2 nodes" in message and "use PostgreSQL" in message
        assert not db.exists()
    finally:
        cluster.communicate("", timeout=120)


@pytest.mark.parametrize("driver_sigterm", [False, True], ids=["ctrl-c", "sigterm-to-driver"])
def test_ctrl_c_of_the_ray_driver_checkpoints_and_resume_finishes(
        tmp_path: Path, ray_address: str, driver_sigterm: bool) -> None:
    """Ctrl-C, or SIGTERM to the driver alone (`timeout`, systemd, a batch scheduler), cancels
    the Ray tasks, which checkpoint; the run exits 130 and resume finishes the job."""
    db = tmp_path / "runs.sqlite"
    ray_args = ["--executor", "ray", "--ray-address", ray_address]
    code, out = interrupted_run(db, *ray_args, "--steps-per-task", "3000",
                                driver_sigterm=driver_sigterm)
    assert code == 130 and "lrlbench resume --experiment" in out, out
    state, checkpoint = rows(db, "select state, checkpoint from jobs")[0]
    assert state == "pending" and checkpoint and Path(checkpoint).exists()
    resumed = lrlbench("resume", "--db", str(db), *ray_args)
    assert resumed.returncode == 0, resumed.stderr
    assert rows(db, "select state, attempt from jobs") == [("done", 2)]
    assert rows(db, "select count(*) from evaluations where kind='final'") == [(4,)]


def test_ray_tasks_start_no_job_after_the_deadline(tmp_path: Path, ray_address: str) -> None:
    db = tmp_path / "runs.sqlite"
    ray_args = ["--executor", "ray", "--ray-address", ray_address]
    drained = lrlbench("run", "--algo", "random", "--orders", "2", *SMOKE, *ray_args,
                       "--db", str(db), "--no-new-jobs-after", "0s")
    assert drained.returncode == 6, drained.stdout + drained.stderr
    assert rows(db, "select state, attempt from jobs") == [("pending", 0)] * 2
    resumed = lrlbench("resume", "--db", str(db), *ray_args)
    assert resumed.returncode == 0, resumed.stderr
    assert rows(db, "select state, attempt from jobs") == [("done", 1)] * 2


def test_ray_resume_algo_runs_only_that_methods_jobs(tmp_path: Path, ray_address: str) -> None:
    db = tmp_path / "runs.sqlite"
    registered = lrlbench("run", "--algo", "sac", "--algo", "random", *SMOKE, "--db", str(db),
                          "--no-new-jobs-after", "0s")  # the grid stored, nothing run
    assert registered.returncode == 6, registered.stdout + registered.stderr
    resumed = lrlbench("resume", "--db", str(db), "--executor", "ray", "--ray-address",
                       ray_address, "--algo", "random")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert rows(db, "select method, state from jobs order by id") == [
        ("sac", "pending"), ("random", "done")]
