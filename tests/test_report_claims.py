"""The paper's claims tested (`report --claims`) on a synthetic database of known returns: each
verdict follows from numbers built by hand, the intervals are the metric functions', and what
cannot be decided says why."""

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
from lrlbench.report.claims import (
    CONTRADICTED,
    GOOD,
    SUPPORTED,
    UNRESOLVED,
    UNTESTABLE,
    claims_table,
)
from lrlbench.report.frames import ReportError, load_results

cli = typer.Typer()
cli.command("report")(report)
cli.callback()(lambda: None)

OFFSETS = (-10.0, 0.0, 10.0)  # added to every return of seeds 0, 1, 2: a small spread
RANDOM, ORACLE = -700.0, 1600.0  # every task; so the normalising span is 2,300


def p_of(diagonal: float, last: list[float]) -> np.ndarray:
    """A 3 × 3 p with p[j, j] = diagonal, last row `last` (its last entry is the diagonal)
    and p[1, 0] halfway between p[0, 0] and the final return on task 0."""
    return np.array([[diagonal, 0.0, 0.0], [(diagonal + last[0]) / 2, diagonal, 0.0], last])


# method: (p on the forward order, seeds); P_final is the last row's mean.
FORWARD_RUNS = {
    "random": (np.full((3, 3), RANDOM), 3),
    "oracle": (np.full((3, 3), ORACLE), 3),
    "sac": (p_of(1500, [-300, -300, 1500]), 3),  # P 300: keeps only the last task
    "l2": (p_of(800, [-400, -400, 800]), 3),  # P 0, and learns each task worse
    "agem": (p_of(1500, [1000, 1000, 1500]), 3),  # P 1166.7
    "gem": (p_of(1500, [0, 0, 1500]), 3),  # P 500: below A-GEM
    "er": (p_of(1500, [1400, 1400, 1500]), 3),  # P 1433.3
    "clos": (p_of(1500, [1500, 1500, 1500]), 3),  # P 1500: the best, and flat
    "apd": (p_of(1500, [1500, 1500, 1500]), 1),  # one run: nothing to resample
}
EWC_OFFSETS = (-300.0, 0.0, 300.0)  # EWC: SAC's returns with a wide spread
SAC_REVERSE = p_of(1500, [300, 300, 1500])  # P 700 on the reverse order: spread 400 / 2300


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> str:
    url = f"sqlite:///{tmp_path_factory.mktemp('claims') / 'runs.sqlite'}"
    store = Store(url, clock=lambda: datetime(2025, 1, 1, tzinfo=UTC))
    store.init_schema()
    exp = store.get_or_create_experiment("grid", {"sac": {"steps_per_task": STEPS}},
                                         provenance=PROV)
    for method, (p, seeds) in FORWARD_RUNS.items():
        for seed in range(seeds):
            add_job(store, exp, method, "forward", FORWARD, seed, p=p + OFFSETS[seed])
    for seed, offset in enumerate(EWC_OFFSETS):
        add_job(store, exp, "ewc", "forward", FORWARD, seed, p=FORWARD_RUNS["sac"][0] + offset)
    for seed in range(3):
        add_job(store, exp, "sac", "reverse", REVERSE, seed, p=SAC_REVERSE + OFFSETS[seed])
    add_job(store, exp, "l2", "forward", FORWARD, 3, p=FORWARD_RUNS["l2"][0], state="running",
            rows=1)
    only_reference = store.get_or_create_experiment(
        "reference-only", {"sac": {"steps_per_task": STEPS}}, provenance=PROV)
    add_job(store, only_reference, "reference", "T0", ("T0",), 0, p=np.array([[1000.0]]))
    partial = store.get_or_create_experiment("partial", {"sac": {"steps_per_task": STEPS}},
                                             provenance=PROV)
    for seed in range(3):
        for method in ("sac", "random", "er"):  # no oracle
            add_job(store, partial, method, "forward", FORWARD, seed,
                    p=FORWARD_RUNS[method][0] + OFFSETS[seed])
    store.close()
    return url


@pytest.fixture(scope="module")
def verdicts(url: str) -> dict[tuple[str, str, str], tuple]:
    table = claims_table(load_results(url, "grid"), reps=500)
    return {(v.claim, v.test, v.basis): v for v in table.verdicts}


def find(verdicts: dict, claim: str, basis: str = "", test: str | None = None):
    hits = [v for (c, t, b), v in verdicts.items()
            if c.startswith(claim) and b == basis and (test is None or test in t)]
    assert len(hits) == 1, (claim, basis, test, [k for k in verdicts if k[0].startswith(claim)])
    return hits[0]


def test_sac_keeps_only_the_last_task(verdicts: dict) -> None:
    last = find(verdicts, "1a")
    assert last.estimate == pytest.approx(1500) and last.verdict == SUPPORTED
    earlier = find(verdicts, "1b")
    assert earlier.estimate == pytest.approx(-300) and earlier.verdict == SUPPORTED
    above_random = find(verdicts, "1c")
    assert above_random.estimate == pytest.approx(-300 - RANDOM)
    assert above_random.verdict == SUPPORTED


def test_a_difference_is_the_bootstrap_difference_of_p(verdicts: dict) -> None:
    """L2 vs SAC on P_final: the estimate and interval of `metrics.difference_with_ci`."""
    v = find(verdicts, "2a", "final")
    l2 = FORWARD_RUNS["l2"][0][-1].mean() + np.array(OFFSETS)
    sac = FORWARD_RUNS["sac"][0][-1].mean() + np.array(OFFSETS)
    assert (v.estimate, v.low, v.high) == pytest.approx(
        metrics.difference_with_ci(l2, sac, reps=500, seed=0))
    assert v.verdict == SUPPORTED and v.runs == "l2 3, sac 3"  # the running l2 job left out
    impedes = find(verdicts, "2b")
    assert impedes.estimate == pytest.approx(800 - 1500) and impedes.verdict == SUPPORTED


def test_overlapping_runs_are_not_resolvable(verdicts: dict) -> None:
    v = find(verdicts, "3a", "final")
    assert v.low < 0 < v.high and v.verdict == UNRESOLVED


def test_a_claim_the_numbers_go_against_is_contradicted(verdicts: dict) -> None:
    v = find(verdicts, "4", "final")
    assert v.estimate == pytest.approx(500 - 3500 / 3) and v.verdict == CONTRADICTED


def test_supervised_comparison_is_not_testable(verdicts: dict) -> None:
    assert find(verdicts, "3b").verdict.startswith(UNTESTABLE)


def test_does_well_is_normalised_p_against_the_bound(verdicts: dict) -> None:
    v = find(verdicts, "5", "final")
    assert v.estimate == pytest.approx((4300 / 3 - RANDOM) / (ORACLE - RANDOM))
    assert v.bound == GOOD and v.verdict == SUPPORTED
    poor = find(verdicts, "10 GEM", "final")
    assert poor.estimate == pytest.approx((500 - RANDOM) / (ORACLE - RANDOM))
    assert poor.verdict == SUPPORTED  # 0.52 < 0.6: GEM performs poorly


def test_one_run_cannot_be_resolved(verdicts: dict) -> None:
    assert find(verdicts, "8", "final").verdict == f"{UNRESOLVED}: one run of apd"


def test_clos_against_the_strongest_rival(verdicts: dict) -> None:
    """6c compares CLOS with the other method of highest mean P: APD (P 1490, one run, so
    no interval: a single run has no spread to resample)."""
    v = find(verdicts, "6c", "final")
    assert "P(clos) − P(apd)" in v.test and v.estimate == pytest.approx(10)
    assert np.isnan(v.low) and v.verdict == f"{UNRESOLVED}: one run of apd"


def test_variation_along_training(verdicts: dict) -> None:
    """Task 0 of ER: 1500, 1475, 1450, 1425, 1400 (finals and the halfway periodic
    evaluations): 25 per step; task 1: 1500, 1450, 1400: 50. CLOS is flat: 0."""
    v = find(verdicts, "7 CLOS is less stable than ER", test="variation")
    assert v.estimate == pytest.approx(0 - (25 + 50) / 2) and v.verdict == CONTRADICTED


def test_order_spread(verdicts: dict) -> None:
    v = find(verdicts, "9 SAC", "final")
    assert v.estimate == pytest.approx((700 - 300) / (ORACLE - RANDOM))
    assert v.verdict == CONTRADICTED  # 0.17 > 0.1: SAC depends on the order
    assert find(verdicts, "9 ER", "final").verdict == f"{UNRESOLVED}: fewer than two orders"


def test_section7_groups(verdicts: dict) -> None:
    """§7's groups: the paper's methods (APD has one run), and the registry's categories as
    far as the experiment has them (no MAS here; CLOS left out of both)."""
    paper = find(verdicts, "11 memory/expansion beat regularisation/gradient (the paper's",
                 "final")
    assert "P(er/apd) − mean P(l2/ewc/agem/gem)" in paper.test
    assert paper.verdict == f"{UNRESOLVED}: one run of apd"
    registry = find(verdicts, "11 memory/expansion beat regularisation/gradient (the regis",
                    "final")
    assert "mas" not in registry.test and "clos" not in registry.test
    ewc = find(verdicts, "10 EWC", "final")
    assert ewc.runs == "ewc 3" and ewc.verdict == SUPPORTED


def test_missing_methods_say_which(url: str) -> None:
    table = claims_table(load_results(url, "partial"), reps=50)
    by_claim = {(v.claim, v.basis): v for v in table.verdicts}
    assert by_claim[("4 GEM beats A-GEM", "final")].verdict == (
        f"{UNRESOLVED}: no complete runs of gem, agem")
    assert by_claim[("8 APD does well", "final")].verdict == (
        f"{UNRESOLVED}: no complete runs of apd")
    assert find({(v.claim, v.test, v.basis): v for v in table.verdicts}, "1a").verdict == (
        SUPPORTED)


def test_normalising_needs_oracle_runs(url: str) -> None:
    table = claims_table(load_results(url, "partial"), reps=50)
    er = [v for v in table.verdicts if v.claim.startswith("5 ER")]
    assert len(er) == 2 and all(v.verdict == f"{UNRESOLVED}: no complete runs of oracle"
                                for v in er)


def test_unknown_order_and_no_lifelong_runs(url: str) -> None:
    with pytest.raises(ReportError, match="orders: forward, reverse"):
        claims_table(load_results(url, "grid"), "shuffled", reps=50)
    with pytest.raises(ReportError, match="no lifelong runs"):
        claims_table(load_results(url, "reference-only"), reps=50)


def test_cli_json_and_one_line_errors(url: str, tmp_path: Path) -> None:
    runner = CliRunner()
    out = runner.invoke(cli, ["report", "--claims", "--db", url, "--experiment", "grid",
                              "--format", "json"])
    assert out.exit_code == 0, out.output
    rows = json.loads(out.output)["rows"]
    assert {r["verdict"] for r in rows} >= {SUPPORTED, CONTRADICTED, UNRESOLVED}
    bad = runner.invoke(cli, ["report", "--claims", "--table", "--db", url])
    assert isinstance(bad.exception, UserError) and "--claims" in str(bad.exception)
    none = runner.invoke(cli, ["report", "--claims", "--db", url, "--experiment",
                               "reference-only"])
    assert isinstance(none.exception, UserError)
    assert "no lifelong runs" in str(none.exception)
