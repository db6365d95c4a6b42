"""The command line as a user runs it: output, files written, and one-line errors."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lrlbench.cli.app import app
from lrlbench.envs import load_suite

SHIPPED = Path(__file__).parents[1] / "tasks" / "dclaw10.toml"
runner = CliRunner()


def lrlbench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "lrlbench", *args], capture_output=True,
                          text=True, timeout=300)


def test_tasks_list_shows_every_task():
    result = runner.invoke(app, ["tasks", "list"])
    assert result.exit_code == 0, result.output
    for task in load_suite().tasks.values():
        assert task.id in result.output and task.shape in result.output, task.id
    assert "shuffled" in result.output


def test_tasks_check_runs_one_random_and_one_scripted_episode_per_task():
    result = runner.invoke(app, ["tasks", "check"])
    assert result.exit_code == 0, result.output
    assert "all 10 tasks build and step" in result.output


def test_bad_suite_file_is_one_line_and_exit_code_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(SHIPPED.read_text().replace("kp = 10.0", "kp = -1.0"))
    result = lrlbench("tasks", "check", "--suite", str(bad))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml: claw.kp: must be in (0, 10000], got -1.0" in lines[0]


def test_train_rejects_unknown_task_with_valid_ids():
    result = lrlbench("train", "--task", "T42", "--steps", "10")
    assert result.returncode == 2
    assert "unknown task 'T42'; valid: T0, T1" in result.stderr


@pytest.mark.slow
def test_train_writes_curve_csv_and_png(tmp_path):
    out = tmp_path / "run"
    result = runner.invoke(app, ["train", "--task", "T2", "--steps", "120", "--random-steps",
                                 "60", "--eval-every", "60", "--eval-episodes", "1",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader((out / "curve.csv").open()))
    assert [int(r["step"]) for r in rows] == [0, 60, 120]
    assert all(float(r["eval_return"]) < 0 for r in rows)  # 120 steps cannot solve the task
    assert (out / "curve.png").stat().st_size > 5_000
    assert (out / "actor.pt").exists()


def test_help_is_fast_and_imports_no_torch():
    """`--help` of the app and its heaviest commands answers without importing torch, MuJoCo
    or Ray (each costs seconds)."""
    code = ("import sys\nfrom lrlbench.cli.app import app\n"
            "for args in (['--help'], ['run', '--help'], ['report', '--help']):\n"
            "    try:\n        app(args)\n    except SystemExit as e:\n"
            "        assert e.code == 0, (args, e.code)\n"
            "print(sorted({'torch', 'mujoco', 'ray'} & set(sys.modules)))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert "--algo" in result.stdout and result.stdout.splitlines()[-1] == "[]", result.stdout


def finished_by_two_revisions(db: Path) -> None:
    """A smoke experiment whose two jobs were finished by revisions aaaaaaaa and bbbbbbbb."""
    from dataclasses import replace

    from lrlbench.db import AttemptProvenance, EvalKind, EvalRow, JobSpec, Store
    from lrlbench.envs import load_suite
    from lrlbench.runner.experiment import build_protocol, load_presets

    protocol = build_protocol(load_suite(), load_presets()["smoke"],
                              {"runner": {"lease_seconds": 60.0}}, None)
    store = Store(f"sqlite:///{db}")
    store.init_schema()
    exp = store.get_or_create_experiment("old-code", protocol.to_dict(),
                                         config_hash=protocol.config_hash())
    store.add_jobs(exp, [JobSpec("sac", "forward", ("T0",), seed) for seed in (0, 1)])
    for sha in "ab":
        job = store.claim_job(exp, "w", 60.0, provenance=replace(
            AttemptProvenance.collect(), git_sha=sha * 40, dirty=False))
        assert job is not None and store.write_evaluations(job.id, job.attempt, [
            EvalRow(EvalKind.FINAL, 0, 0, "T0", 160, 1.0, 0.0, 0.0, 1)])
        assert store.finish_job(job.id, job.attempt)
    store.close()


def test_resume_says_when_finished_jobs_came_from_other_code(tmp_path):
    from conftest import dump

    db = tmp_path / "runs.sqlite"
    finished_by_two_revisions(db)
    before = dump(f"sqlite:///{db}")
    result = lrlbench("resume", "--db", str(db))
    assert result.returncode == 0, result.stderr
    first = result.stdout.splitlines()[0]
    assert first.startswith("note: 2 finished job(s) of experiment 'old-code' were computed by "
                            "other or uncommitted code (aaaaaaaa (1 job), bbbbbbbb (1 job))")
    assert "nothing to do" in result.stdout
    refused = lrlbench("resume", "--db", str(db), "--require-same-code")
    assert refused.returncode == 2
    (line,) = refused.stderr.strip().splitlines()
    assert "aaaaaaaa (1 job), bbbbbbbb (1 job)" in line and "--require-same-code refuses" in line
    assert dump(f"sqlite:///{db}") == before
    status = subprocess.run([sys.executable, "-m", "lrlbench", "status", "--db", str(db)],
                            capture_output=True, text=True, timeout=300,
                            env={**os.environ, "COLUMNS": "200"})
    assert status.returncode == 0, status.stderr
    assert "aaaaaaaa" in status.stdout and "bbbbbbbb" in status.stdout
    info = lrlbench("db", "info", "--db", str(db))
    assert "aaaaaaaa (1 job), bbbbbbbb (1 job)" in " ".join(info.stdout.split())


@pytest.fixture(scope="module")
def smoke_db(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished smoke experiment of two methods (~20 s), shared by the status tests."""
    db = tmp_path_factory.mktemp("smoke") / "runs.sqlite"
    result = subprocess.run([sys.executable, "-m", "lrlbench", "run", "--algo", "sac", "--algo",
                             "ewc", "--preset", "smoke", "--workers", "1", "--db", str(db)],
                            capture_output=True, text=True, timeout=600, cwd=db.parent)
    assert result.returncode == 0, result.stderr
    return db


@pytest.mark.slow
def test_status_fits_80_columns_without_cutting_names(smoke_db: Path):
    result = subprocess.run([sys.executable, "-m", "lrlbench", "status", "--db", str(smoke_db)],
                            capture_output=True, text=True, timeout=300,
                            env={**os.environ, "COLUMNS": "80"})
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert all(len(line) <= 80 for line in lines), lines
    rows = [[c.strip() for c in line.split("│")[1:-1]] for line in lines if "│" in line]
    assert [r[1] for r in rows] == ["sac", "ewc"] and [r[4] for r in rows] == ["done"] * 2
    assert "…" not in result.stdout
    note = " ".join(result.stdout.split())
    assert "left out to fit 80 columns: " in note and "heartbeat" in note
    wide = subprocess.run([sys.executable, "-m", "lrlbench", "status", "--db", str(smoke_db)],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "COLUMNS": "200"})
    assert "heartbeat" in wide.stdout and "left out" not in wide.stdout
