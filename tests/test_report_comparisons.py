"""rliable's comparisons (`report --comparisons`, `--fig profiles`) on a synthetic database of
known final returns: every printed number against the metric functions on hand-built score
matrices, the figure's curves, and the one-line errors."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
import typer
from test_report import FORWARD, PROV, REVERSE, STEPS, add_job
from typer.testing import CliRunner

from lrlbench import metrics
from lrlbench.cli.common import UserError
from lrlbench.cli.report import report
from lrlbench.db import Store
from lrlbench.report import comparisons
from lrlbench.report.comparisons import comparisons_table, profile_with_ci, score_matrices
from lrlbench.report.figures import figure
from lrlbench.report.frames import ReportError, load_results

# Final returns (the last row of p), by position in the run's order.
SAC_FWD, SAC_REV = [900, 450, 0], [90, 540, 1800]  # reverse: T2, T1, T0
L2_0, L2_1 = [450, 900, 900], [0, 90, 450]
# The same as scores (return / 900) by task id T0, T1, T2, computed by hand.
SAC = np.array([[1.0, 0.5, 0.0], [2.0, 0.6, 0.1]])
L2 = np.array([[0.5, 1.0, 1.0], [0.0, 0.1, 0.5]])
GAP_SAC, GAP_L2 = 2.8 / 6, 2.9 / 6  # mean of max(1 − s, 0)
P_SAC_L2 = (1.0 + 0.5 + 0.0) / 3  # per task: 4/4, 2/4, 0/4 pairs where sac scores above l2

cli = typer.Typer()
cli.command("report")(report)
cli.callback()(lambda: None)


def p_ending(last: list[float]) -> np.ndarray:
    """A 3 × 3 matrix whose last row is `last` (the earlier rows do not enter)."""
    return np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], last])


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> str:
    url = f"sqlite:///{tmp_path_factory.mktemp('cmp') / 'runs.sqlite'}"
    store = Store(url, clock=lambda: datetime(2025, 1, 1, tzinfo=UTC))
    store.init_schema()
    exp = store.get_or_create_experiment("cmp", {"sac": {"steps_per_task": STEPS}},
                                         provenance=PROV)
    add_job(store, exp, "sac", "forward", FORWARD, 0, p=p_ending(SAC_FWD))
    add_job(store, exp, "sac", "reverse", REVERSE, 0, p=p_ending(SAC_REV))
    add_job(store, exp, "l2", "forward", FORWARD, 0, p=p_ending(L2_0))
    add_job(store, exp, "l2", "forward", FORWARD, 1, p=p_ending(L2_1))
    add_job(store, exp, "ewc", "forward", FORWARD, 0, p=p_ending(L2_0), state="running",
            rows=1)
    waiting = store.get_or_create_experiment("waiting", {"sac": {"steps_per_task": STEPS}},
                                             provenance=PROV)
    add_job(store, waiting, "sac", "forward", FORWARD, 0, state="pending")
    store.close()
    return url


@pytest.fixture(scope="module")
def results(url: str):
    return load_results(url, "cmp")


def test_scores_are_final_returns_over_threshold_by_task_id(results) -> None:
    scores = score_matrices(results, None, None, 900.0)
    assert scores.tasks == ["T0", "T1", "T2"] and list(scores.by_method) == ["sac", "l2"]
    np.testing.assert_allclose(scores.by_method["sac"], SAC)
    np.testing.assert_allclose(scores.by_method["l2"], L2)
    assert "ewc: 1 running" in scores.notes[0]


def test_table_numbers_equal_the_metric_functions(results) -> None:
    frame = comparisons_table(results, threshold=900.0).frame
    gap_sac, gap_l2, pair = frame.to_dict("records")
    assert (gap_sac["x"], gap_l2["x"], pair["x"], pair["y"]) == ("sac", "l2", "sac", "l2")
    for row, expected, ci in ((gap_sac, GAP_SAC, metrics.bootstrap_ci(metrics.optimality_gap,
                                                                       SAC)),
                              (gap_l2, GAP_L2, metrics.bootstrap_ci(metrics.optimality_gap,
                                                                    L2)),
                              (pair, P_SAC_L2, metrics.bootstrap_ci(
                                  metrics.probability_of_improvement, SAC, L2))):
        assert row["estimate"] == pytest.approx(expected)
        assert (row["estimate"], row["low"], row["high"]) == pytest.approx(tuple(map(float, ci)))
        assert row["low"] <= row["estimate"] <= row["high"]
    assert (pair["runs_x"], pair["runs_y"]) == (2, 2)


def test_cli_prints_the_table_in_every_format(url: str) -> None:
    result = CliRunner().invoke(cli, ["report", "--comparisons", "--db", url, "--experiment",
                                      "cmp", "--format", "json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)["rows"]
    assert [r["statistic"] for r in rows] == ["optimality gap", "optimality gap", "P(X > Y)"]
    assert rows[2]["estimate"] == pytest.approx(P_SAC_L2)
    rich = CliRunner().invoke(cli, ["report", "--comparisons", "--db", url, "--experiment",
                                    "cmp"])
    assert rich.exit_code == 0, rich.output
    low, high = metrics.bootstrap_ci(metrics.optimality_gap, SAC)[1:]
    assert f"{GAP_SAC:.2f} [{low:.2f}, {high:.2f}]" in rich.stdout
    assert "score = final return / 900" in " ".join(rich.stdout.split())
    md = CliRunner().invoke(cli, ["report", "--comparisons", "--db", url, "--experiment", "cmp",
                                  "--format", "md", "--threshold", "450"])
    assert md.exit_code == 0 and "| P(X > Y) | sac | l2 | 0.50 [" in md.stdout


@pytest.mark.parametrize(("args", "message"), [
    (["--experiment", "cmp", "--algo", "sac"], "at least two methods"),
    (["--experiment", "waiting"], "no complete job in experiment 'waiting'"),
    (["--experiment", "cmp", "--threshold", "0"], "--threshold must be > 0"),
    (["--forgetting"], "choose one of --table"),
])
def test_cli_bad_input_is_one_line(url: str, args: list[str], message: str) -> None:
    result = CliRunner().invoke(cli, ["report", "--comparisons", "--db", url, *args])
    assert isinstance(result.exception, UserError), result.output
    assert message in str(result.exception) and "\n" not in str(result.exception)


def test_profiles_figure_draws_the_metric_with_bands(results, url: str, tmp_path: Path) -> None:
    fig = figure("profiles", results)
    (ax,) = fig.axes
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    curve = lines["sac (n = 2)"]
    taus = curve.get_xdata()
    assert taus[0] == 0.0 and taus[-1] == pytest.approx(2.0)
    np.testing.assert_allclose(curve.get_ydata(), metrics.performance_profile(SAC, taus))
    assert len(ax.collections) == 2  # a band per method
    out = tmp_path / "profiles.png"
    result = CliRunner().invoke(cli, ["report", "--fig", "profiles", "--db", url,
                                      "--experiment", "cmp", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "performance profiles" in result.stdout and out.stat().st_size > 5_000


def test_profile_in_chunks_equals_one_bootstrap(monkeypatch: pytest.MonkeyPatch) -> None:
    taus = np.linspace(0, 2, 11)
    whole = metrics.bootstrap_ci(lambda s: metrics.performance_profile(s, taus), SAC, reps=50)
    monkeypatch.setattr(comparisons, "CHUNK", 50 * SAC.size * 3)  # 3 τ per chunk
    for got, want in zip(profile_with_ci(SAC, taus, reps=50), whole, strict=True):
        np.testing.assert_allclose(got, want)


def test_mixed_task_sets_are_refused(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'mixed.sqlite'}"
    store = Store(url)
    store.init_schema()
    exp = store.get_or_create_experiment("m", {"sac": {"steps_per_task": STEPS}},
                                         provenance=PROV)
    add_job(store, exp, "sac", "forward", FORWARD, 0, p=p_ending(SAC_FWD))
    add_job(store, exp, "sac", "other", ("T0", "T1", "T3"), 0, p=p_ending(SAC_FWD))
    store.close()
    with pytest.raises(ReportError, match="do not all cover the tasks T0, T1, T2, T3"):
        score_matrices(load_results(url), None, None, 900.0)
