"""What a job cost and how far its policies drifted, as the database stores them (schema 4)
and Table 1 shows them."""

from __future__ import annotations

import csv
import io

import pytest
from conftest import lrlbench, rows


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("costs")
    db = folder / "runs.sqlite"
    result = lrlbench("run", "--algo", "sac", "--algo", "oracle", "--algo", "ewc", "--preset",
                      "smoke", "--workers", "1", "--db", str(db), cwd=folder)
    assert result.returncode == 0, result.stderr
    return db


def test_every_attempt_records_its_wall_time_steps_and_peak_memory(finished) -> None:
    attempts = rows(finished, "select j.method, a.wall_s, a.env_steps, a.peak_rss_bytes "
                              "from attempts a join jobs j on j.id = a.job_id")
    assert len(attempts) == 3
    for _method, wall_s, steps, rss in attempts:
        assert wall_s > 0 and steps == 2 * 160 and rss > 100 * 2**20


def test_the_memory_a_method_keeps_is_stored_with_the_job(finished) -> None:
    kept = dict(rows(finished, "select method, method_bytes from jobs"))
    assert kept["sac"] == 0 and kept["ewc"] > 0  # EWC keeps anchors and Fisher diagonals


def test_each_past_tasks_policy_drift_is_stored_and_shown(finished) -> None:
    drift = {m: (kl, a) for m, kl, a in rows(
        finished, "select j.method, d.kl, d.action_distance from policy_drift d "
                  "join jobs j on j.id = d.job_id where d.task_index = 0")}
    assert drift["oracle"] == (0.0, 0.0) and min(drift["sac"]) > 0
    table = lrlbench("report", "--table", "--format", "csv", "--db", str(finished))
    assert table.returncode == 0, table.stderr
    by_method = {r["method"]: r for r in csv.DictReader(io.StringIO(table.stdout))}
    assert float(by_method["oracle"]["drift_action"]) == float(by_method["oracle"]["drift_kl"])
    assert float(by_method["oracle"]["drift_kl"]) == 0.0
    assert float(by_method["sac"]["drift_kl"]) == pytest.approx(drift["sac"][0])
    assert float(by_method["sac"]["drift_action"]) == pytest.approx(drift["sac"][1])
    # The bounded action distance is the displayed column; the unbounded KL only in the numbers.
    shown = lrlbench("report", "--table", "--format", "md", "--db", str(finished)).stdout
    assert "drift ‖Δa‖" in shown and "drift KL" not in shown and "drift ‖Δa‖: mean" in shown
    assert float(by_method["ewc"]["memory_mib"]) > 0 and float(by_method["sac"]["wall_h"]) > 0


def test_the_drift_figure_plots_each_past_task_of_each_run(finished, tmp_path) -> None:
    out = tmp_path / "drift.png"
    result = lrlbench("report", "--fig", "drift", "--db", str(finished), "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert out.stat().st_size > 10_000
