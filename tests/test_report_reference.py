"""Issue 15's reports on synthetic databases whose every number is computed by hand: reference
runs (the learning table and Continual World's FT), the multitask upper bound, P_best, the
comparison against the paper and against a second database, narrow terminals, and exports."""

from __future__ import annotations

import csv
import os
import sqlite3
import subprocess
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from io import StringIO
from pathlib import Path

import numpy as np
import pytest
import typer
from rich.console import Console
from scipy import stats
from typer.testing import CliRunner

from lrlbench.cli.common import UserError
from lrlbench.cli.export import export
from lrlbench.cli.report import report
from lrlbench.db import EvalRow, JobSpec, Provenance, Store, TrainRow
from lrlbench.report.calibrate import calibrate
from lrlbench.report.compare import against_paper, split_against
from lrlbench.report.frames import ReportError, load_results
from lrlbench.report.learning import learning_table
from lrlbench.report.tables import forgetting_table, method_table, rich_table
from lrlbench.report.transfer import forward_transfer

PROV = Provenance("0" * 40, False, {"lrlbench": "test"}, "testhost")
S = 100  # steps per task; one periodic evaluation halfway through each task
PROTOCOL = {"sac": {"steps_per_task": S}, "eval_every": 50}
ORDER = ("T0", "T1")


def add(store: Store, exp: int, method: str, order_id: str, order: Sequence[str], seed: int,
        points: Sequence[tuple[str, int, int, Sequence[float]]], log: bool = False) -> None:
    """A done job with these (kind, i, step, returns) evaluations; success = return ≥ 900."""
    store.add_jobs(exp, [JobSpec(method, order_id, tuple(order), seed)])
    job = store.claim_job(exp, "w", 60.0)
    rows = [EvalRow(kind, i, j, order[j], step, float(r), 1.0, float(r >= 900), 5)
            for kind, i, step, returns in points for j, r in enumerate(returns)]
    assert store.write_evaluations(job.id, job.attempt, rows)
    if log:
        store.write_train_log(job.id, job.attempt, [TrainRow(10, 0, {"loss": 1.5}),
                                                    TrainRow(20, 0, {"loss": 0.5})])
    # The joint multi-task job's p matrix has one row, as the worker tells finish_job.
    assert store.finish_job(job.id, job.attempt, rows=1 if method == "multitask" else None)


def curve(a: float, b: float, c: float) -> list[tuple[str, int, int, list[float]]]:
    """A reference run: initial a, halfway b, final c."""
    return [("initial", -1, 0, [a]), ("periodic", 0, S // 2, [b]), ("final", 0, S, [c])]


def lifelong(b: Sequence[float], half0: Sequence[float], p0: Sequence[float],
             half1: Sequence[float], p1: Sequence[float]) -> list:
    return [("initial", -1, 0, b), ("periodic", 0, S // 2, half0), ("final", 0, S, p0),
            ("periodic", 1, S + S // 2, half1), ("final", 1, 2 * S, p1)]


def build(path: Path, *, shift: float = 0.0, protocol: dict | None = None) -> str:
    url = f"sqlite:///{path}"
    store = Store(url, clock=lambda: datetime(2025, 1, 1, tzinfo=UTC))
    store.init_schema()
    exp = store.get_or_create_experiment("exp", protocol or PROTOCOL, provenance=PROV)
    # reference runs: T0 seed 0 reaches 900 at the end, seed 1 halfway; T1 halfway
    add(store, exp, "reference", "T0", ("T0",), 0, curve(0, 500, 1000))
    add(store, exp, "reference", "T0", ("T0",), 1, curve(0, 1000, 1000))
    add(store, exp, "reference", "T1", ("T1",), 0, curve(0, 1000, 1000))
    add(store, exp, "random", "forward", ORDER, 0,
        lifelong([0, 0], [0, 0], [0, 0], [0, 0], [0, 0]))
    add(store, exp, "sac", "forward", ORDER, 0,
        lifelong([0, 0], [1000, 100], [1000, 200], [500, 600], [400 + shift, 1000 + shift]),
        log=True)
    for seed, extra in enumerate((0.0, 10.0, -10.0), start=1):  # three more sac, two l2
        add(store, exp, "sac", "forward", ORDER, seed,
            lifelong([0, 0], [0, 0], [800, 0], [0, 0], [400 + extra + shift, 1000 + shift]))
    for seed in range(2):
        add(store, exp, "l2", "forward", ORDER, seed,
            lifelong([0, 0], [0, 0], [100, 0], [0, 0], [50, 50]))
    add(store, exp, "multitask", "forward", ORDER, 0,
        [("initial", -1, 0, [0, 0]), ("periodic", 0, 50, [300, 300]),
         ("final", 0, 2 * S, [800, 600])])
    store.close()
    return url


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> str:
    return build(tmp_path_factory.mktemp("ref") / "runs.sqlite")


@pytest.fixture(scope="module")
def results(url: str):
    return load_results(url)


def test_learning_table_by_hand(results) -> None:
    t = learning_table(results)
    rows = {r["task"]: r for r in t.frame.to_dict("records")}
    t0, t1 = rows["T0"], rows["T1"]
    assert (t0["seeds"], t0["reached"], t0["first_step_mean"]) == (2, 2, 75.0)
    assert t0["first_step_std"] == pytest.approx(50 / 2 ** .5)
    assert (t0["best_mean"], t0["final_mean"], t0["success_mean"]) == (1000, 1000, 1)
    assert (t1["seeds"], t1["first_step_mean"], t1["best_mean"]) == (1, 50.0, 1000)
    assert np.isnan(t1["best_std"])
    assert learning_table(results, 1001).frame.reached.tolist() == [0, 0]
    assert t.cells()[0][:3] == ["T0", "0.1k ± 0.0k", "2/2"]


def test_cw_forward_transfer_by_hand(results) -> None:
    """low 0 (random), high 1000 (each task's reference best). Reference AUCs: T0 seeds
    0, .5, 1 → .5 and 0, 1, 1 → .75, mean .625; T1 .75. sac seed 0: task 0 curve 0, 1, 1 → .75,
    FT_0 = (.75 − .625)/.375 = 1/3; task 1 curve .2, .6, 1 → .6, FT_1 = (.6 − .75)/.25 = −.6."""
    job = results.jobs.index[(results.jobs.method == "sac") & (results.jobs.seed == 0)]
    transfer = forward_transfer(results, job.to_numpy())
    assert transfer.ft[0] == pytest.approx((1 / 3 - 0.6) / 2)
    assert "lack seed(s)" not in (transfer.note or "")
    others = results.jobs.index[(results.jobs.method == "sac") & (results.jobs.seed > 0)]
    assert "reference runs lack seed(s) 2, 3" in forward_transfer(results, others.to_numpy()).note
    assert np.isfinite(forward_transfer(results, job.to_numpy(), "success").ft[0])


def test_table_with_multitask_p_best_and_ft(results) -> None:
    table = method_table(results, reps=200)
    rows = {r["method"]: r for r in table.frame.to_dict("records")}
    assert list(table.frame.method) == ["sac", "random", "multitask", "l2"]
    mt = rows["multitask"]
    assert (mt["category"], mt["P_final"], mt["P_best"], mt["runs"]) == ("upper bound", 700,
                                                                         700, 1)
    assert np.isnan(mt["BWT"]) and np.isnan(mt["FT"]) and mt["success"] == 0
    # its one row is the joint training's end: no zero-shot entry, whatever K (here 2)
    assert np.isnan(mt["FWT_init"]) and np.isnan(mt["forgetting"])
    sac = rows["sac"]
    # P_final per run: 700, 700, 705, 695; seed 0's best point is after task 0 (600) or the
    # end (700): 700; the others' best is the end
    assert sac["P_final"] == pytest.approx(700) and sac["P_best"] == pytest.approx(700)
    l2 = rows["l2"]
    assert l2["P_best"] == pytest.approx(50) and l2["forgetting"] == pytest.approx(50)
    assert table.has_ft and any("post hoc" in n for n in table.notes)
    assert "reference" not in set(table.frame.method)
    cw = method_table(results, ["l2"], forgetting_measure="cw", reps=10).frame.forgetting[0]
    assert cw == pytest.approx(25)  # (100 − 50 + 0) / 2


def test_per_task_forgetting_table(results) -> None:
    frame, notes = forgetting_table(results)
    assert list(frame.columns) == ["T0", "T1", "mean"]
    assert notes[-1].startswith("forgetting: max_{j≤l<K−1}")
    assert frame.loc["l2", "T0"] == 50 and np.isnan(frame.loc["l2", "T1"])
    assert frame.loc["sac", "T0"] == pytest.approx((600 + 400 + 390 + 410) / 4)
    assert "multitask" not in frame.index
    # its mean is Table 1's, measure for measure
    for measure in ("max", "cw"):
        mean = forgetting_table(results, measure=measure)[0]["mean"]
        table = method_table(results, forgetting_measure=measure, reps=10).frame
        for method, value in mean.items():
            assert value == pytest.approx(table.forgetting[table.method == method].item())


def test_against_paper_spearman(results) -> None:
    c = against_paper(results)
    rows = {r["method"]: r for r in c.frame.to_dict("records")}
    assert rows["sac"]["paper_mean"] == -535.57 and rows["oracle"]["paper_std"] == 131.97
    assert rows["oracle"]["runs"] == 0 and rows["multitask"]["paper_mean"] != rows[
        "multitask"]["paper_mean"]  # NaN: not in the paper
    # in both: sac 700, random 0, l2 50; paper: sac −535.57 > l2 −618.87 > random −810.43
    assert "1.000 over 3 method(s) in both" in c.notes[0]
    assert "CoRL" in c.notes[1] and "Yang" in c.notes[1]


def test_against_another_database(url: str, tmp_path: Path) -> None:
    shifted = build(tmp_path / "b.sqlite", shift=-100)  # sac 100 lower there, l2 the same
    result = run_cli("--table", "--db", url, "--against", shifted, "--format", "csv")
    assert result.exit_code == 0, result.output
    rows = {r["method"]: r for r in csv.DictReader(StringIO(result.stdout))}
    assert float(rows["sac"]["diff"]) == pytest.approx(100) and rows["sac"]["differs"] == "True"
    assert float(rows["l2"]["diff"]) == 0 and rows["l2"]["differs"] == "False"
    # Welch's t interval, not a bootstrap's (too narrow at a few runs a side): sac's P per run
    # 700, 700, 705, 695 on both sides (shifted), variance 50/3 each, 6 degrees of freedom
    half = stats.t.ppf(0.975, 6) * (2 * 50 / 3 / 4) ** 0.5
    assert float(rows["sac"]["low"]) == pytest.approx(100 - half)
    assert rows["multitask"]["low"] == ""  # one run on each side: no interval
    other = build(tmp_path / "c.sqlite", protocol={**PROTOCOL, "eval_every": 25})
    message = user_error(run_cli("--table", "--db", url, "--against", f"{other}:exp"))
    assert "different protocols" in message and message.endswith("differ: eval_every")
    newer = tmp_path / "d.sqlite"
    build(newer)
    with sqlite3.connect(newer) as conn:
        conn.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    assert "newer lrlbench" in user_error(run_cli("--table", "--db", url, "--against",
                                                  f"sqlite:///{newer}"))


def test_split_against() -> None:
    assert split_against("sqlite:///a/runs.sqlite:exp") == ("sqlite:///a/runs.sqlite", "exp")
    assert split_against("sqlite:///a/runs.sqlite") == ("sqlite:///a/runs.sqlite", None)
    assert split_against("postgresql://u:p@h:5432/db") == ("postgresql://u:p@h:5432/db", None)
    assert split_against("postgresql://u:p@h:5432/db:e1") == ("postgresql://u:p@h:5432/db",
                                                              "e1")
    assert split_against("runs.sqlite:exp") == ("runs.sqlite", "exp")


def test_learning_cli_and_figure(url: str, tmp_path: Path) -> None:
    result = run_cli("--learning", "--db", url, "--format", "md")
    assert result.exit_code == 0 and "| T0 | 0.1k ± 0.0k | 2/2 |" in result.stdout
    out = tmp_path / "learning.png"
    result = run_cli("--fig", "learning", "--db", url, "--out", str(out))
    assert result.exit_code == 0, result.output
    assert "the learning curves, 2 panel(s)" in " ".join(result.stdout.split())


def test_table_fits_80_columns_without_cutting_names(results) -> None:
    buffer = StringIO()
    Console(file=buffer, width=80, color_system=None).print(rich_table(method_table(
        results, reps=10), 80))
    text = buffer.getvalue()
    assert max(len(line) for line in text.splitlines()) <= 80
    assert "…" not in text and "multitask" in text and "upper bound" in text
    assert "left out to fit 80 columns: IQM [95 % CI]" in " ".join(text.split())


def test_cli_in_a_pipe_at_80_columns(url: str) -> None:
    done = subprocess.run([sys.executable, "-m", "lrlbench", "report", "--table", "--db", url],
                          capture_output=True, text=True, env=os.environ | {"COLUMNS": "80"},
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert max(len(line) for line in done.stdout.splitlines()) <= 80 and "…" not in done.stdout
    assert "left out to fit 80 columns" in " ".join(done.stdout.split())


# -- exports ------------------------------------------------------------------------------------

app = typer.Typer()
app.command("report")(report)
app.command("export")(export)


def run_cli(*args: str):
    return CliRunner().invoke(app, ["report", *args])


def run_export(*args: str):
    return CliRunner().invoke(app, ["export", *args])


def user_error(result) -> str:
    assert isinstance(result.exception, UserError), result.output
    return str(result.exception)


N_JOBS, SAC0 = 10, "job-5-sac-forward-s0"


def test_export_csv_read_back_and_idempotent(url: str, tmp_path: Path) -> None:
    for _ in range(2):
        result = run_export("--to", "csv", str(tmp_path), "--db", url)
        assert result.exit_code == 0, result.output
    with (tmp_path / "exp" / "scalars.csv").open() as f:
        scalars = list(csv.DictReader(f))
    sac = {(r["tag"], int(r["step"])): float(r["value"]) for r in scalars if r["job_id"] == "5"}
    assert sac[("eval/T1/return", 100)] == 200 and sac[("eval/T1/return", 150)] == 600
    assert sac[("eval/T0/success", 100)] == 1 and sac[("train/loss", 20)] == 0.5
    assert len(scalars) == len({(r["job_id"], r["tag"], r["step"]) for r in scalars})
    with (tmp_path / "exp" / "params.csv").open() as f:
        params = {(r["job_id"], r["key"]): r["value"] for r in csv.DictReader(f)}
    assert params[("5", "sac.steps_per_task")] == "100" and params[("5", "job.seed")] == "0"
    assert params[("11", "job.method")] == "multitask"


def test_export_tensorboard_read_back(url: str, tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    for _ in range(2):
        assert run_export("--to", "tensorboard", str(tmp_path), "--db", url).exit_code == 0
    runs = sorted(p.name for p in (tmp_path / "exp").iterdir())
    assert len(runs) == N_JOBS + 1 and SAC0 in runs
    acc = EventAccumulator(str(tmp_path / "exp" / SAC0), size_guidance={"scalars": 0})
    acc.Reload()
    t1 = [(e.step, e.value) for e in acc.Scalars("eval/T1/return")]
    assert t1 == [(0, 0), (50, 100), (100, 200), (150, 600), (200, 1000)]  # once each
    assert [(e.step, e.value) for e in acc.Scalars("train/loss")] == [(10, 1.5), (20, 0.5)]
    config = acc.Tensors("config")[0].tensor_proto.string_val[0].decode()
    assert '"job.method": "sac"' in config and '"sac.steps_per_task": "100"' in config


def test_export_mlflow_read_back(url: str, tmp_path: Path) -> None:
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    for _ in range(2):
        result = run_export("--to", "mlflow", uri, "--db", url)
        assert result.exit_code == 0, result.output
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("lrlbench/exp")
    runs = client.search_runs([exp.experiment_id])
    assert len(runs) == N_JOBS + 1
    sac = next(r for r in runs if r.info.run_name == SAC0)
    assert sac.data.params["job.seed"] == "0" and sac.data.params["eval_every"] == "50"
    history = client.get_metric_history(sac.info.run_id, "eval/T1/return")
    assert sorted((m.step, m.value) for m in history) == [(0, 0), (50, 100), (100, 200),
                                                          (150, 600), (200, 1000)]


def test_export_missing_extra_names_the_install(url: str, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    for name in [m for m in sys.modules if m.split(".")[0] in ("tensorboard", "mlflow")]:
        monkeypatch.setitem(sys.modules, name, None)  # every import of them now fails
    monkeypatch.setitem(sys.modules, "tensorboard", None)
    monkeypatch.setitem(sys.modules, "mlflow", None)
    assert user_error(run_export("--to", "tensorboard", str(tmp_path), "--db", url)) == (
        "--to tensorboard needs the tensorboard extra: pip install 'lrlbench[tensorboard]'")
    assert "pip install 'lrlbench[mlflow]'" in user_error(
        run_export("--to", "mlflow", "sqlite:///x.db", "--db", url))
    assert "unknown --to 'wandb'" in user_error(run_export("--to", "wandb", "x", "--db", url))


# -- calibration ---------------------------------------------------------------------------------

def reference_run(store: Store, exp: int, task: str, seed: int, returns: Sequence[float],
                  std: float, method: str = "reference") -> None:
    """A done reference run evaluated every S/4 steps (returns at 0, 25, 50, 75, 100); a
    random run of one task: its initial and final evaluations (two returns)."""
    store.add_jobs(exp, [JobSpec(method, task, (task,), seed)])
    job = store.claim_job(exp, "w", 60.0)
    kinds = ["initial", "periodic", "periodic", "periodic", "final"][-len(returns):]
    kinds[0] = "initial"
    rows = [EvalRow(kind, -1 if kind == "initial" else 0, 0, task, n * S // 4, float(r), std,
                    float(r >= 900), 10) for n, (kind, r) in enumerate(zip(kinds, returns,
                                                                             strict=True))]
    assert store.write_evaluations(job.id, job.attempt, rows)
    assert store.finish_job(job.id, job.attempt)


def test_calibrate_picks_the_fastest_tasks_their_budget_and_the_final_episodes(
        tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'cal.sqlite'}"
    store = Store(url)
    store.init_schema()
    exp = store.get_or_create_experiment("cal", {"sac": {"steps_per_task": S},
                                                 "eval_every": S // 4}, provenance=PROV)
    curves = {"T0": [[0, 500, 950, 1000, 1000]] * 3,  # every seed from 50 on
              # every seed ≥ 900 at 25, but seed 2 dips at 50: at 75 and 100 again
              "T1": [[0, 950, 1000, 1000, 1000], [0, 950, 1000, 950, 1000],
                     [0, 950, 800, 950, 1000]],
              "T2": [[0, 1000, 1000, 1000, 1000]] * 2 + [[0, 100, 200, 300, 400]]}  # one never
    for task, runs in curves.items():
        for seed, returns in enumerate(runs):
            reference_run(store, exp, task, seed, returns, std=200.0)
    store.close()
    c = calibrate(load_results(url, "cal"), n_tasks=2)
    assert c.tasks == ["T0", "T1"] and c.steps_per_task == 75
    budgets = dict(zip(c.frame.task, c.frame.budget, strict=True))
    assert budgets["T0"] == 50 and budgets["T1"] == 75 and np.isnan(budgets["T2"])
    # std 200 and range 1000 (initial 0 to best 1000): (200 / (0.05 · 1000))² = 16 episodes.
    assert c.span == 1000 and c.within_std == 200 and c.n_final_episodes == 16
    assert "initial evaluation" in c.low_basis
    # Over every task the narrowest range is T2's, 0 to (1000 + 1000 + 400) / 3 = 800: 25.
    assert c.n_final_every_task == 25
    with pytest.raises(ReportError, match=r"only 2 task\(s\) \(T0, T1\) reach 900 on every "
                       r"one of ≥ 3 seeds; 3 are needed"):
        calibrate(load_results(url, "cal"), n_tasks=3)
    result = run_cli("--calibrate", "--calibrate-tasks", "2", "--db", url, "--format", "md")
    assert result.exit_code == 0, result.output
    assert "protocol: tasks T0, T1, steps_per_task 75, n_final_episodes 16" in result.stdout
    assert "--calibrate-tasks must be ≥ 1, got 0" in user_error(
        run_cli("--calibrate", "--calibrate-tasks", "0", "--db", url))
    # Random runs of T0 only (they cover their order's tasks): T0's random reference is
    # theirs (100), T1's and T2's still the reference runs' initial evaluation (0).
    store = Store(url)
    for seed in range(3):
        reference_run(store, exp, "T0", seed, [0, 100], std=50.0, method="random")
    store.close()
    c = calibrate(load_results(url, "cal"), n_tasks=2)
    assert dict(zip(c.frame.task, c.frame.low, strict=True)) == {"T0": 100, "T1": 0, "T2": 0}
    assert c.span == 900 and c.n_final_episodes == 20  # (200 / (0.05 · 900))² = 19.8
    assert c.low_basis.endswith("initial evaluation on T1, T2, which no random run has")


def test_calibrate_without_reference_runs_is_one_line(url: str) -> None:
    lone = load_results(url).select(["sac"])
    with pytest.raises(ReportError, match="no reference runs in experiment 'exp'"):
        calibrate(lone)
