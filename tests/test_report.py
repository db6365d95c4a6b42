"""Reports from a synthetic database of known matrices: every table cell against a hand
computation, every figure's panels and series, every output format, and the error cases."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from datetime import UTC, datetime
from io import StringIO
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import typer
from matplotlib.collections import LineCollection
from matplotlib.container import BarContainer
from typer.testing import CliRunner

from lrlbench import metrics
from lrlbench.cli.common import UserError
from lrlbench.cli.report import report
from lrlbench.db import AttemptProvenance, EvalRow, JobSpec, Provenance, Store
from lrlbench.db.provenance import mixture_note
from lrlbench.report.figures import figure, figure_note, save_figure
from lrlbench.report.frames import ReportError, load_results
from lrlbench.report.tables import method_table, render

PROV = Provenance("0" * 40, False, {"lrlbench": "test"}, "testhost")
STEPS = 100  # steps per task
FORWARD, REVERSE = ("T0", "T1", "T2"), ("T2", "T1", "T0")


def _rows(kind: str, i: int, step: int, order: Sequence[str], returns: Sequence[float],
          success: Sequence[float] | None = None) -> list[EvalRow]:
    success = success if success is not None else [0.0] * len(order)
    return [EvalRow(kind, i, j, order[j], step, float(r), 1.0, float(s), 5)
            for j, (r, s) in enumerate(zip(returns, success, strict=True))]


def add_job(store: Store, exp: int, method: str, order_id: str, order: Sequence[str],
            seed: int, *, p: np.ndarray | None = None, initial: Sequence[float] | None = None,
            success: np.ndarray | None = None, state: str = "done", rows: int | None = None,
            trains: bool = True, provenance: AttemptProvenance | None = None) -> None:
    """One job through the Store as a worker writes it: initial, then per task a periodic
    evaluation halfway (the mean of the neighbouring finals) and the final one; `rows` stops
    after that many tasks (a running job), state 'failed' fails it, 'pending' leaves it."""
    store.add_jobs(exp, [JobSpec(method, order_id, tuple(order), seed)])
    if state == "pending":
        return
    job = store.claim_job(exp, "w", 60.0, provenance=provenance)
    assert job is not None and job.method == method and job.seed == seed
    k = len(order)
    b = np.asarray(initial if initial is not None else np.zeros(k))
    written = [*_rows("initial", -1, 0, order, b)]
    for i in range(k if rows is None else rows):
        before = b if i == 0 else p[i - 1]
        written += _rows("periodic", i, i * STEPS + STEPS // 2, order, (before + p[i]) / 2)
        written += _rows("final", i, (i + 1) * STEPS if trains else 0, order, p[i],
                         None if success is None else success[i])
    assert store.write_evaluations(job.id, job.attempt, written)
    if state == "done":
        assert store.finish_job(job.id, job.attempt)
    elif state == "failed":
        assert store.finish_job(job.id, job.attempt, error="RuntimeError: boom")


# Hand-made matrices; the expected table values below are computed from them by hand.
ORACLE_0 = np.array([[50, 0, 0], [50, 60, 0], [50, 60, 70]], float)  # P 60
ORACLE_1 = np.array([[70, 0, 0], [70, 80, 0], [70, 80, 90]], float)  # P 80
RANDOM = np.array([[-10, -20, -30]] * 3, float)  # P −20, b = the same
SAC_FWD = np.array([[10, 0, 0], [4, 20, 2], [3, 6, 30]], float)  # on T0, T1, T2
SAC_REV = np.array([[20, 1, 1], [10, 30, 5], [5, 10, 40]], float)  # on T2, T1, T0
L2 = np.array([[100, 0, 0], [100, 100, 0], [100, 100, 100]], float)  # P 100
SAC_SUCCESS_FWD = np.array([[1, 0, 0], [0, 1, 0], [0, 0.5, 1]])
SAC_SUCCESS_REV = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]])


def new_store(path: Path) -> tuple[str, Store]:
    """An empty results database at `path`, with its URL."""
    url = f"sqlite:///{path}"
    store = Store(url, clock=lambda: datetime(2025, 1, 1, tzinfo=UTC))
    store.init_schema()
    return url, store


def add_experiment(store: Store, name: str) -> int:
    return store.get_or_create_experiment(name, {"sac": {"steps_per_task": STEPS}},
                                          provenance=PROV)


def build(path: Path) -> str:
    url, store = new_store(path)
    exp = add_experiment(store, "exp")
    ones = np.ones((3, 3))
    add_job(store, exp, "oracle", "forward", FORWARD, 0, p=ORACLE_0, success=ones)
    add_job(store, exp, "oracle", "forward", FORWARD, 1, p=ORACLE_1, success=ones)
    add_job(store, exp, "random", "forward", FORWARD, 0, p=RANDOM, initial=RANDOM[0],
            trains=False)
    add_job(store, exp, "sac", "forward", FORWARD, 0, p=SAC_FWD, initial=[-1, -2, -3],
            success=SAC_SUCCESS_FWD)
    add_job(store, exp, "sac", "reverse", REVERSE, 0, p=SAC_REV, success=SAC_SUCCESS_REV)
    add_job(store, exp, "l2", "forward", FORWARD, 0, p=L2, success=ones)
    add_job(store, exp, "ewc", "forward", FORWARD, 0, p=SAC_FWD, state="running", rows=1)
    add_job(store, exp, "gem", "forward", FORWARD, 0, p=SAC_FWD, state="failed", rows=1)
    add_job(store, exp, "er", "forward", FORWARD, 0, state="pending")

    single = add_experiment(store, "single")
    add_job(store, single, "retired", "forward", FORWARD, 0, p=L2)  # not registered
    add_job(store, single, "sac", "forward", FORWARD, 0, p=SAC_FWD, initial=[-1, -2, -3])
    mixed = add_experiment(store, "mixed")
    add_job(store, mixed, "sac", "forward", FORWARD, 0, p=SAC_FWD)
    add_job(store, mixed, "sac", "pair", ("T0", "T1"), 0, p=SAC_FWD[:2, :2])
    waiting = add_experiment(store, "waiting")
    add_job(store, waiting, "sac", "forward", FORWARD, 0, state="pending")
    store.close()
    return url


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> str:
    return build(tmp_path_factory.mktemp("report") / "runs.sqlite")


@pytest.fixture(scope="module")
def results(url: str):
    return load_results(url, "exp")


# -- frames -----------------------------------------------------------------------------------


def test_frames_read_every_job_and_place_evaluations(results) -> None:
    jobs = results.jobs
    assert len(jobs) == 9
    assert jobs.complete.sum() == 6
    assert dict(zip(jobs.method, jobs.category, strict=True))["l2"] == "regularisation"
    assert results.methods()[:3] == ["oracle", "random", "sac"]  # baselines first
    finals = results.finals(results.complete_ids())
    np.testing.assert_array_equal(finals.p[3], SAC_FWD)
    np.testing.assert_array_equal(finals.initial[3], [-1, -2, -3])
    np.testing.assert_array_equal(finals.task_ids[4], REVERSE)
    # random never trains (global step 0), its finals still sit after each task on the axis
    random_id = jobs.index[jobs.method == "random"][0]
    ev = results.evaluations
    finals_x = ev[(ev.job_id == random_id) & (ev.kind == "final")].x.unique()
    assert sorted(finals_x) == [100, 200, 300]
    assert (ev.kind == "periodic").sum() == 6 * 9 + 2 * 3  # complete jobs, then ewc and gem


def test_unregistered_method_is_reported_last_as_other(url: str) -> None:
    table = method_table(load_results(url, "single"))
    assert list(zip(table.frame.category, table.frame.method, strict=True)) == [
        ("baseline", "sac"), ("other", "retired")]


def test_frames_can_leave_periodic_rows_out(url: str, results) -> None:
    lean = load_results(url, "exp", periodic=False)
    assert set(lean.evaluations.kind) == {"initial", "final"}
    ids = lean.complete_ids()
    np.testing.assert_array_equal(lean.finals(ids).p, results.finals(ids).p)


# -- the table ----------------------------------------------------------------------------------


def table_rows(results, methods: list[str] | None = None, order_id: str | None = None
               ) -> dict[str, dict]:
    table = method_table(results, methods, order_id)
    return {r["method"]: r for r in table.frame.to_dict("records")}


def test_table_cells_equal_hand_computation(results) -> None:
    rows = table_rows(results)
    oracle, rnd, sac, l2 = rows["oracle"], rows["random"], rows["sac"], rows["l2"]
    assert (oracle["P_final"], oracle["P_std"], oracle["runs"]) == (70, pytest.approx(200 ** .5), 2)
    assert oracle["IQM"] == pytest.approx((60 + 70 + 70 + 80) / 4)  # 50 60 70 70 80 90
    assert (oracle["BWT"], oracle["forgetting"], oracle["FWT_init"],
            oracle["success"]) == (0, 0, 0, 1)
    assert rnd["P_final"] == -20 and np.isnan(rnd["P_std"]) and rnd["runs"] == 1
    assert rnd["IQM"] == -20 and np.isnan(rnd["IQM_low"]) and np.isnan(rnd["IQM_high"])
    assert (rnd["BWT"], rnd["FWT_init"], rnd["forgetting"], rnd["success"]) == (0, 0, 0, 0)
    # sac forward: P 13, BWT −10.5, FWT 3.5 (b = −1 −2 −3), success 1.5 / 3
    # sac reverse: P 55/3, BWT ((5 − 20) + (10 − 30)) / 2 = −17.5, FWT (1 + 5) / 2, success 1/3
    assert sac["P_final"] == pytest.approx((13 + 55 / 3) / 2)
    assert sac["P_std"] == pytest.approx((55 / 3 - 13) / 2 ** .5)
    assert sac["BWT"] == pytest.approx(-14.0) and sac["forgetting"] == pytest.approx(14.0)
    assert sac["FWT_init"] == pytest.approx(3.25)
    assert sac["success"] == pytest.approx((0.5 + 1 / 3) / 2)
    assert sac["IQM"] == pytest.approx((5 + 6 + 10 + 30) / 4)  # 3 5 6 10 30 40
    assert (l2["P_final"], l2["BWT"], l2["runs"], l2["category"]) == (100, 0, 1, "regularisation")


def test_table_iqm_interval_strata_are_task_ids_not_positions(results) -> None:
    """The reverse run's last row [5, 10, 40] is on T2, T1, T0: by task it is [40, 10, 5]."""
    sac = table_rows(results)["sac"]
    by_task = metrics.iqm_with_ci(np.array([[3, 6, 30], [40, 10, 5]], float))
    by_position = metrics.iqm_with_ci(np.array([[3, 6, 30], [5, 10, 40]], float))
    assert by_task != by_position
    assert (sac["IQM"], sac["IQM_low"], sac["IQM_high"]) == pytest.approx(by_task)


def test_table_grouped_by_category_then_sorted_by_p(results) -> None:
    table = method_table(results)
    # l2 has the best P but is a regularisation method: it comes after every baseline
    assert list(table.frame.method) == ["oracle", "sac", "random", "l2"]
    assert table.note == ("3 of 9 jobs not complete and excluded "
                          "(ewc: 1 running; gem: 1 failed; er: 1 pending)")


def test_table_filters_by_method_and_order(results) -> None:
    assert list(table_rows(results, ["sac", "random"])) == ["sac", "random"]
    rows = table_rows(results, order_id="reverse")
    assert list(rows) == ["sac"] and rows["sac"]["P_final"] == pytest.approx(55 / 3)


def test_markdown_cells(results) -> None:
    text = render(method_table(results), "md")
    lines = [line for line in text.splitlines() if line.startswith("| ")]
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    assert cells[0] == ["category", "method", "P final", "P std", "P best†", "IQM [95 % CI]",
                        "BWT", "FWT init", "forgetting", "success", "runs"]
    by_method = {row[1]: row for row in cells[1:]}
    assert by_method["oracle"][:5] == ["baseline", "oracle", "70.00", "14.14", "70.00"]
    assert by_method["oracle"][6:] == ["0.00", "0.00", "0.00", "100.0%", "2"]
    assert by_method["random"][2:] == ["-20.00", "n/a", "-20.00", "-20.00 [n/a]", "0.00", "0.00",
                                       "0.00", "0.0%", "1"]
    _, low, high = metrics.iqm_with_ci(np.array([[3, 6, 30], [40, 10, 5]], float))
    # P best: forward's best point is after task 2 (13), reverse's after task 2 (55/3)
    assert by_method["sac"][2:] == ["15.67", "3.77", "15.67", f"12.75 [{low:.2f}, {high:.2f}]",
                                    "-14.00", "3.25", "14.00", "41.7%", "2"]
    assert "† P best: each run's evaluation point" in text and "post hoc" in text
    assert "_3 of 9 jobs not complete and excluded" in text


def test_csv_json_latex_parse(results) -> None:
    table = method_table(results)
    frame = pd.read_csv(StringIO(render(table, "csv")))
    assert list(frame.method) == ["oracle", "sac", "random", "l2"]
    assert frame.P_final.tolist() == pytest.approx([70, (13 + 55 / 3) / 2, -20, 100])
    assert frame.P_std.isna().tolist() == [False, False, True, True]
    data = json.loads(render(table, "json"))
    assert data["k"] == 3 and data["experiment"] == "exp" and data["note"] == table.note
    assert data["rows"][2]["method"] == "random" and data["rows"][2]["P_std"] is None
    latex = render(table, "latex")
    assert latex.count(r"\begin{tabular}") == 1 and r"\end{tabular}" in latex
    assert r"70.00 & 14.14" in latex and latex.count(r"\midrule") == 2  # header, one category


# -- figures ------------------------------------------------------------------------------------


def series(ax) -> list[str]:
    """The labelled artists of a panel (what its legend lists)."""
    return ax.get_legend_handles_labels()[1]


def bar_heights(ax) -> list[list[float]]:
    return [[bar.get_height() for bar in c] for c in ax.containers
            if isinstance(c, BarContainer)]


def test_fig2_a_panel_per_method_with_references(results) -> None:
    fig = figure("2", results)
    assert [ax.get_title().split(" —")[0] for ax in fig.axes] == ["sac", "l2"]
    for ax in fig.axes:
        assert len(series(ax)) == 3 and {"oracle", "random"} <= set(series(ax))
        assert [t.get_text() for t in ax.get_xticklabels()] == list(FORWARD)
    sac = fig.axes[0]
    (heights,) = bar_heights(sac)
    assert heights == pytest.approx([(3 + 40) / 2, (6 + 10) / 2, (30 + 5) / 2])  # by task id
    oracle = next(line for line in sac.get_lines() if line.get_label() == "oracle")
    assert list(oracle.get_ydata()) == pytest.approx([60, 70, 80])
    assert "ewc: 1 running" in figure_note(fig)


def test_fig2_references_drawn_even_when_not_selected(results) -> None:
    fig = figure("2", results, ["sac"])
    assert len(fig.axes) == 1 and set(series(fig.axes[0])) == {"sac", "oracle", "random"}
    assert len(fig.legends[0].get_texts()) == 3  # bars, oracle, random


def test_fig3_a_panel_per_task_a_line_per_method(results) -> None:
    fig = figure("3", results)
    assert len(fig.axes) == 3
    assert [ax.get_title() for ax in fig.axes] == [f"task {t} (trained {n}/3)"
                                                   for n, t in enumerate(FORWARD, 1)]
    labels = series(fig.axes[0])
    assert labels == ["oracle", "random", "sac", "l2", "ewc (1 of 1 runs incomplete)"]
    sac = next(line for line in fig.axes[0].get_lines() if line.get_label() == "sac")
    assert list(sac.get_xdata()) == [0, 50, 100, 150, 200, 250, 300]
    assert list(sac.get_ydata()) == pytest.approx([-1, 4.5, 10, 7, 4, 3.5, 3])  # on T0
    ewc = next(line for line in fig.axes[0].get_lines() if "ewc" in line.get_label())
    assert list(ewc.get_xdata()) == [0, 50, 100]  # drawn as far as it got, dashed
    assert ewc.get_linestyle() == "--" and sac.get_linestyle() == "-"
    (boundaries,) = [c for c in fig.axes[1].collections if isinstance(c, LineCollection)]
    assert sorted(segment[0, 0] for segment in boundaries.get_segments()) == [100, 200]
    note = figure_note(fig)
    assert "order 'forward' shown; also in this experiment: reverse" in note
    assert "ewc: 1 running; er: 1 pending" in note and "gem: 1 failed" in note
    assert figure("3", results, order_id="reverse").axes[0].get_title().startswith("task T2")


def test_fig4_a_series_per_order(results) -> None:
    fig = figure("4", results)
    (ax,) = fig.axes
    assert series(ax) == ["forward", "reverse"]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["oracle", "random", "sac", "l2"]
    forward, reverse = bar_heights(ax)
    assert forward == pytest.approx([70, -20, 13, 100])
    assert np.isnan(reverse).tolist() == [True, True, False, True]
    assert reverse[2] == pytest.approx(55 / 3)


def test_matrix_a_heatmap_per_method(results) -> None:
    fig = figure("matrix", results)
    heatmaps = [ax for ax in fig.axes if ax.images]
    assert [ax.get_title() for ax in heatmaps] == [
        "oracle (2 run(s))", "random (1 run(s))", "sac (1 run(s))", "l2 (1 run(s))",
        "ewc (1 run(s), 1 incomplete)"]  # er never started, gem failed
    oracle = heatmaps[0].images[0].get_array()
    np.testing.assert_allclose(oracle, (ORACLE_0 + ORACLE_1) / 2)
    ewc = heatmaps[4].images[0].get_array()
    assert ewc.mask.tolist() == [[False] * 3, [True] * 3, [True] * 3]
    assert len(fig.axes) == 6  # and one colour bar


def test_figures_count_only_the_runs_they_draw(tmp_path: Path) -> None:
    """A queued job adds nothing to a panel's mean, so the panel must not count it as a run."""
    url, store = new_store(tmp_path / "runs.sqlite")
    exp = add_experiment(store, "exp")
    add_job(store, exp, "l2", "forward", FORWARD, 0, p=L2)
    add_job(store, exp, "ewc", "forward", FORWARD, 0, p=SAC_FWD, state="running", rows=1)
    # queued after the others: a claim takes the oldest pending job
    add_job(store, exp, "l2", "forward", FORWARD, 1, state="pending")
    add_job(store, exp, "ewc", "forward", FORWARD, 1, state="pending")
    store.close()
    queued = load_results(url, "exp")
    heatmaps = [ax for ax in figure("matrix", queued).axes if ax.images]
    assert [ax.get_title() for ax in heatmaps] == ["l2 (1 run(s))",
                                                  "ewc (1 run(s), 1 incomplete)"]
    assert series(figure("3", queued).axes[0]) == ["l2", "ewc (1 of 1 runs incomplete)"]


@pytest.mark.parametrize(("name", "suffix", "magic"), [
    ("2", ".png", b"\x89PNG"), ("3", ".svg", b"<?xml"), ("4", ".pdf", b"%PDF"),
    ("matrix", ".png", b"\x89PNG")])
def test_every_figure_is_written(results, tmp_path: Path, name: str, suffix: str,
                                 magic: bytes) -> None:
    path = save_figure(figure(name, results), tmp_path / f"fig{suffix}")
    assert path.read_bytes().startswith(magic) and path.stat().st_size > 5_000


def test_mixed_k_and_nothing_to_draw_are_report_errors(url: str) -> None:
    mixed = load_results(url, "mixed")
    for draw in (lambda: method_table(mixed), lambda: figure("2", mixed),
                 lambda: figure("4", mixed)):
        with pytest.raises(ReportError, match=r"K=2 \(sac ×1\); K=3 \(sac ×1\)"):
            draw()
    assert len(figure("matrix", mixed, order_id="pair").axes) == 2  # one order is one K
    assert len(figure("3", mixed).axes) == 3  # the first order, K = 3
    waiting = load_results(url, "waiting")
    with pytest.raises(ReportError, match="no complete job in experiment 'waiting' yet "
                       r"\(1 of 1 jobs not complete and excluded \(sac: 1 pending\)\)"):
        method_table(waiting)
    with pytest.raises(ReportError, match="has been evaluated yet"):
        figure("3", waiting)


# -- the command --------------------------------------------------------------------------------

cli = typer.Typer()
cli.command("report")(report)
cli.callback()(lambda: None)  # a group, so the command is invoked by its name


def run_cli(*args: str):
    return CliRunner().invoke(cli, ["report", *args])


def user_error(result) -> str:
    """The message of the UserError that lrlbench's main() prints with exit code 2."""
    assert isinstance(result.exception, UserError), result.output
    return str(result.exception)


def test_cli_table_formats(url: str, tmp_path: Path) -> None:
    result = run_cli("--table", "--db", url, "--experiment", "exp", "--format", "csv")
    assert result.exit_code == 0, result.output
    frame = pd.read_csv(StringIO(result.stdout))
    assert list(frame.method) == ["oracle", "sac", "random", "l2"]
    assert "note: 3 of 9 jobs not complete" in result.stderr
    out = tmp_path / "t.json"
    result = run_cli("--table", "--db", url, "--experiment", "exp", "--format", "json",
                     "--algo", "sac", "--out", str(out))
    assert result.exit_code == 0 and f"wrote {out}" in result.stdout
    assert [r["method"] for r in json.loads(out.read_text())["rows"]] == ["sac"]
    result = run_cli("--table", "--db", url, "--experiment", "single")
    assert result.exit_code == 0, result.output
    assert "13.00" in result.stdout and "n/a" in result.stdout  # one run: no std, no CI


def test_cli_figure_written_and_reported(url: str, tmp_path: Path) -> None:
    out = tmp_path / "curves.svg"
    result = run_cli("--fig", "3", "--db", url, "--out", str(out), "--experiment", "exp")
    assert result.exit_code == 0, result.output
    assert f"wrote {out} (Fig. 3, 3 panel(s), experiment exp)" in " ".join(result.stdout.split())
    assert "note: " in result.stdout and out.read_text().startswith("<?xml")


@pytest.mark.parametrize(("args", "message"), [
    (["--table", "--db", "{missing}"], "no database at"),
    (["--table", "--db", "{empty}"], "no experiments in"),
    (["--table", "--db", "{url}", "--experiment", "nope"],
     "no experiment named 'nope'; existing: exp, single, mixed, waiting"),
    (["--table", "--db", "{url}", "--experiment", "mixed"], "mixes runs with different"),
    (["--fig", "4", "--db", "{url}", "--experiment", "waiting"], "no complete job"),
    (["--table", "--db", "{url}", "--experiment", "exp", "--algo", "apd"],
     "no jobs of method 'apd' in experiment 'exp'; it has: oracle, random, sac, l2, ewc, gem, er"),
    (["--table", "--db", "{url}", "--experiment", "exp", "--order", "sideways"],
     "no jobs with order 'sideways'"),
    (["--table", "--db", "{url}", "--experiment", "exp", "--algo", "l2", "--order", "reverse"],
     "no jobs of l2 with order 'reverse' in experiment 'exp'"),
    (["--table", "--db", "{url}", "--experiment", "exp", "--algo", "er"],
     "no complete job in experiment 'exp' yet (1 of 1 jobs not complete and excluded (er: 1 "
     "pending))"),
    (["--db", "{url}"], "choose one of --table, --fig"),
    (["--table", "--fig", "2", "--db", "{url}"], "choose one of --table, --fig"),
    (["--learning", "--db", "{url}", "--experiment", "exp"],
     "no reference runs in experiment 'exp'; add them with lrlbench run --algo reference"),
    (["--fig", "2", "--against", "paper", "--db", "{url}"], "--against applies to --table"),
    (["--claims", "--algo", "nosuch", "--db", "{url}"], "--algo does not apply to --claims"),
    (["--learning", "--order", "forward", "--strict", "--db", "{url}"],
     "--order and --strict do not apply to --learning"),
    (["--table", "--against", "paper", "--strict", "--db", "{url}"],
     "--strict does not apply to --table --against"),
    (["--table", "--forgetting-measure", "earlier", "--db", "{url}"],
     "unknown --forgetting-measure 'earlier'; valid: max, cw"),
    (["--claims", "--forgetting-measure", "cw", "--db", "{url}"],
     "--forgetting-measure applies to --table (without --against) and --forgetting"),
    (["--table", "--against", "paper", "--forgetting-measure", "cw", "--db", "{url}"],
     "--forgetting-measure applies to --table (without --against) and --forgetting"),
    (["--fig", "5", "--db", "{url}"], "unknown figure '5'"),
    (["--fig", "2", "--db", "{url}", "--out", "{tmp}/fig.jpg"], "choose a .png, .svg or .pdf"),
    (["--table", "--format", "html", "--db", "{url}"], "unknown format 'html'"),
])
def test_cli_errors(url: str, tmp_path: Path, args: list[str], message: str) -> None:
    empty = tmp_path / "empty.sqlite"
    Store(f"sqlite:///{empty}").init_schema()
    values = {"url": url, "missing": str(tmp_path / "none.sqlite"), "empty": str(empty),
              "tmp": str(tmp_path)}
    result = run_cli(*(a.format(**values) for a in args))
    assert message in user_error(result)
    assert not (tmp_path / "none.sqlite").exists()  # a report never creates a database


# -- provenance: jobs computed by different code or setups -------------------------------------

def made_by(sha: str, **changes: object) -> AttemptProvenance:
    """A faked attempt provenance: another revision (or machine, device, ...)."""
    return replace(AttemptProvenance(
        lrlbench_version="0.2.0", git_sha=sha * 40, dirty=False, torch_version="2.5.0",
        mujoco_version="3.2.0", numpy_version="2.1.0", dm_control_version="1.0.20",
        host="host-a", cpu="CPU X", device="cpu", precision="fp32"), **changes)


@pytest.fixture(scope="module")
def two_revisions(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Three complete sac runs by revision aaaaaaaa and one by bbbbbbbb (on a GPU)."""
    url = f"sqlite:///{tmp_path_factory.mktemp('provenance') / 'runs.sqlite'}"
    store = Store(url)
    store.init_schema()
    exp = store.get_or_create_experiment("code", {"sac": {"steps_per_task": STEPS}},
                                         provenance=PROV)
    for seed in range(3):
        add_job(store, exp, "sac", "forward", FORWARD, seed, p=SAC_FWD, provenance=made_by("a"))
    add_job(store, exp, "sac", "forward", FORWARD, 3, p=SAC_FWD,
            provenance=made_by("b", device="cuda:0"))
    add_job(store, exp, "l2", "forward", FORWARD, 0, p=L2, provenance=made_by("a"))
    store.close()
    return url


MIXED = ("jobs computed by 2 code revisions: aaaaaaaa (4 jobs), bbbbbbbb (1 job); "
         "2 devices: cpu (4 jobs), cuda:0 (1 job)")


def test_table_notes_jobs_of_two_revisions_with_counts(two_revisions: str) -> None:
    results = load_results(two_revisions)
    table = method_table(results)
    assert table.note is None and table.provenance == MIXED
    assert method_table(results, ["l2"]).provenance is None  # one revision among l2's jobs
    assert MIXED in render(table, "md") and json.loads(render(table, "json"))["provenance"] == MIXED
    with pytest.raises(ReportError) as excinfo:
        method_table(results, strict=True)
    assert "\n" not in str(excinfo.value) and MIXED in str(excinfo.value)


def test_figures_note_jobs_of_two_revisions(two_revisions: str, tmp_path: Path) -> None:
    results = load_results(two_revisions)
    for name in ("2", "3", "4", "matrix"):
        assert MIXED in figure_note(figure(name, results)), name
        with pytest.raises(ReportError, match="--strict"):
            figure(name, results, strict=True)


def test_cli_strict_refuses_mixed_code_in_one_line(two_revisions: str, tmp_path: Path) -> None:
    result = run_cli("--table", "--db", two_revisions)
    assert result.exit_code == 0, result.output
    assert MIXED in " ".join(result.stdout.split())  # the rich table's caption
    result = run_cli("--table", "--db", two_revisions, "--format", "csv")
    assert result.exit_code == 0 and f"note: {MIXED}" in " ".join(result.stderr.split())
    out = tmp_path / "t.csv"
    for args in (["--table", "--out", str(out)], ["--fig", "2", "--out", str(tmp_path / "f.png")],
                 ["--forgetting"]):
        result = run_cli(*args, "--db", two_revisions, "--strict")
        message = user_error(result)
        assert message.startswith("--strict: ") and "aaaaaaaa (4 jobs), bbbbbbbb (1 job)" in message
    assert not out.exists() and not (tmp_path / "f.png").exists()


def test_mixture_note_names_dirty_trees_machines_and_unknown() -> None:
    a, dirty = made_by("a"), made_by("a", dirty=True)
    assert mixture_note([a, a]) is None and mixture_note([AttemptProvenance()] * 2) is None
    assert mixture_note([dirty, dirty]) == "jobs computed by a dirty tree: aaaaaaaa+dirty (2 jobs)"
    assert mixture_note([a, made_by("a", host="host-b", precision="bf16")]) == (
        "jobs computed by 2 machines: host-a (1 job), host-b (1 job); "
        "2 precisions: fp32 (1 job), bf16 (1 job)")
    assert mixture_note([a, AttemptProvenance()]).startswith(
        "jobs computed by 2 code revisions: aaaaaaaa (1 job), unknown (1 job)")
