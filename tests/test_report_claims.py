"""The paper's claims tested (`report --claims`) on a synthetic database of known returns: each
verdict follows from numbers built by hand, the intervals are Welch's (checked against SciPy's
t-test), and what cannot be decided says why."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import numpy as np
import pytest
import typer
from scipy import stats
from test_report import FORWARD, PROV, REVERSE, STEPS, add_job
from typer.testing import CliRunner

from lrlbench import metrics
from lrlbench.cli.common import UserError
from lrlbench.cli.report import report
from lrlbench.db import Store
from lrlbench.report.claims import (
    CONTRADICTED,
    CONTRAST,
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

OFFSETS = np.array([-1.0, 0.0, 1.0])  # × a method's spread, added to every return of seed s
RANDOM, ORACLE = -700.0, 1600.0  # every task; so the normalising span is 2,300


def p_of(diagonal: float, last: list[float], middle: float | None = None) -> np.ndarray:
    """A 3 × 3 p with p[j, j] = diagonal, last row `last` (its last entry is the diagonal)
    and p[1, 0] = `middle` (default: halfway between p[0, 0] and the final return on task 0)."""
    middle = (diagonal + last[0]) / 2 if middle is None else middle
    return np.array([[diagonal, 0.0, 0.0], [middle, diagonal, 0.0], last])


# method: (p on the forward order, seeds, spread); means are those of p (offsets sum to 0).
FORWARD_RUNS = {
    "random": (np.full((3, 3), RANDOM), 3, 20.0),
    "oracle": (np.full((3, 3), ORACLE), 3, 30.0),
    "sac": (p_of(1500, [-300, -300, 1500]), 3, 10.0),  # P 300: keeps only the last task
    "l2": (p_of(800, [-400, -400, 800]), 3, 15.0),  # P 0, and learns each task worse
    "ewc": (p_of(1500, [-300, -300, 1500]), 3, 300.0),  # SAC's means, a wide spread
    "agem": (p_of(1500, [1000, 1000, 1500]), 3, 10.0),  # P 1166.7
    "gem": (p_of(1500, [0, 0, 1500]), 3, 25.0),  # P 500: below A-GEM
    "er": (p_of(1500, [1400, 1400, 1500]), 3, 10.0),  # P 1433.3, forgets steadily
    "clos": (p_of(1500, [1500, 1500, 1500], middle=900), 3, 5.0),  # P 1500, dips and recovers
    "apd": (p_of(1500, [1500, 1500, 1500]), 1, 0.0),  # one run: nothing to resample
}
SAC_REVERSE = p_of(1500, [300, 300, 1500])  # P 700 on the reverse order
ER_REVERSE_SPREAD = 300.0  # ER on the reverse order: its forward means, noisy seeds
TOST_SPREAD = 115.0  # APD's seeds on both orders in experiment "tost": see its test


def p_final(method: str) -> np.ndarray:
    p, seeds, spread = FORWARD_RUNS[method]
    return p[-1].mean() + spread * OFFSETS[:seeds]


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> str:
    url = f"sqlite:///{tmp_path_factory.mktemp('claims') / 'runs.sqlite'}"
    store = Store(url, clock=lambda: datetime(2025, 1, 1, tzinfo=UTC))
    store.init_schema()
    exp = store.get_or_create_experiment("grid", {"sac": {"steps_per_task": STEPS}},
                                         provenance=PROV)
    for method, (p, seeds, spread) in FORWARD_RUNS.items():
        for seed in range(seeds):
            add_job(store, exp, method, "forward", FORWARD, seed, p=p + spread * OFFSETS[seed])
    for seed in range(3):
        add_job(store, exp, "sac", "reverse", REVERSE, seed, p=SAC_REVERSE + 10 * OFFSETS[seed])
        add_job(store, exp, "er", "reverse", REVERSE, seed,
                p=FORWARD_RUNS["er"][0] + ER_REVERSE_SPREAD * OFFSETS[seed])
        add_job(store, exp, "clos", "reverse", REVERSE, seed,
                p=FORWARD_RUNS["clos"][0] + 5 * OFFSETS[seed])
    add_job(store, exp, "l2", "forward", FORWARD, 3, p=FORWARD_RUNS["l2"][0], state="running",
            rows=1)
    only_reference = store.get_or_create_experiment(
        "reference-only", {"sac": {"steps_per_task": STEPS}}, provenance=PROV)
    add_job(store, only_reference, "reference", "T0", ("T0",), 0, p=np.array([[1000.0]]))
    partial = store.get_or_create_experiment("partial", {"sac": {"steps_per_task": STEPS}},
                                             provenance=PROV)
    for seed in range(3):
        for method in ("sac", "random", "er"):  # no oracle
            p, _, spread = FORWARD_RUNS[method]
            add_job(store, partial, method, "forward", FORWARD, seed, p=p + spread * OFFSETS[seed])
    tost = store.get_or_create_experiment("tost", {"sac": {"steps_per_task": STEPS}},
                                          provenance=PROV)
    for seed in range(3):
        for method in ("random", "oracle"):
            p, _, spread = FORWARD_RUNS[method]
            add_job(store, tost, method, "forward", FORWARD, seed, p=p + spread * OFFSETS[seed])
        for order, tasks in (("forward", FORWARD), ("reverse", REVERSE)):
            add_job(store, tost, "apd", order, tasks, seed,
                    p=FORWARD_RUNS["apd"][0] + TOST_SPREAD * OFFSETS[seed])
    single = store.get_or_create_experiment("single", {"sac": {"steps_per_task": STEPS}},
                                            provenance=PROV)
    for seed in range(3):
        add_job(store, single, "sac", "T0", ("T0",), seed, p=np.array([[1000.0 + seed]]))
    store.close()
    return url


@pytest.fixture(scope="module")
def verdicts(url: str) -> list:
    return claims_table(load_results(url, "grid"), ).verdicts


def find(verdicts: list, claim: str, basis: str = "", test: str | None = None):
    hits = [v for v in verdicts if v.claim.startswith(claim) and v.basis == basis
            and (test is None or test in v.test)]
    assert len(hits) == 1, (claim, basis, test, [v.claim for v in verdicts])
    return hits[0]


def test_welch_interval_is_scipys() -> None:
    a, b = np.array([1.0, 4.0, 2.5]), np.array([0.0, -1.0, 3.0, 0.5])
    point, low, high = metrics.welch_interval((a, b), (1.0, -1.0))
    ci = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert point == pytest.approx(a.mean() - b.mean())
    assert (low, high) == pytest.approx((ci.low, ci.high))
    one = stats.ttest_1samp(a, 0.0).confidence_interval(0.95)
    assert metrics.welch_interval((a,), (1.0,))[1:] == pytest.approx((one.low, one.high))
    assert np.isnan(metrics.welch_interval((a, a[:1]), (1.0, -1.0))[1])


def test_sac_keeps_only_the_last_task(verdicts: list) -> None:
    last = find(verdicts, "1a")
    assert last.estimate == pytest.approx(1500) and last.verdict == SUPPORTED
    earlier = find(verdicts, "1b")  # the best earlier task, per run
    assert earlier.estimate == pytest.approx(-300) and earlier.verdict == SUPPORTED
    above_random = find(verdicts, "1c")
    assert above_random.estimate == pytest.approx(-300 - RANDOM)
    assert above_random.verdict == SUPPORTED


def test_a_difference_is_welchs(verdicts: list) -> None:
    """L2 vs SAC on P_final: Welch's interval of the two methods' P, the running l2 job left
    out."""
    v = find(verdicts, "2a", "final")
    assert (v.estimate, v.low, v.high) == pytest.approx(
        metrics.welch_interval((p_final("l2"), p_final("sac")), (1.0, -1.0)))
    assert v.verdict == SUPPORTED and v.runs == "l2 3, sac 3"
    impedes = find(verdicts, "2b")
    assert impedes.estimate == pytest.approx(800 - 1500) and impedes.verdict == SUPPORTED


def test_overlapping_runs_are_not_resolvable(verdicts: list) -> None:
    v = find(verdicts, "3a", "final")
    assert v.low < 0 < v.high and v.verdict == UNRESOLVED
    ewc_l2 = find(verdicts, "3b", "final")  # 300 apart, but EWC's seeds ±300: t with ~2 dof
    assert ewc_l2.estimate == pytest.approx(300) and ewc_l2.verdict == UNRESOLVED


def test_a_claim_the_numbers_go_against_is_contradicted(verdicts: list) -> None:
    v = find(verdicts, "4", "final")
    assert v.estimate == pytest.approx(500 - 3500 / 3) and v.verdict == CONTRADICTED


def test_supervised_comparisons_are_not_testable(verdicts: list) -> None:
    assert find(verdicts, "3c").verdict.startswith(UNTESTABLE)
    assert find(verdicts, "13").verdict.startswith(UNTESTABLE)


def test_does_well_is_normalised_p_with_the_references_spread(verdicts: list) -> None:
    """ER: (1433.3 + 700) / 2300 = 0.93; the interval is Welch's of P − 0.4 P_random −
    0.6 P_oracle, moved onto the normalised scale."""
    v = find(verdicts, "5", "final")
    assert v.estimate == pytest.approx((4300 / 3 - RANDOM) / (ORACLE - RANDOM))
    _, low, high = metrics.welch_interval(
        (p_final("er"), p_final("random"), p_final("oracle")), (1.0, GOOD - 1, -GOOD))
    assert (v.low, v.high) == pytest.approx((GOOD + low / 2300, GOOD + high / 2300))
    assert v.bound == GOOD and v.verdict == SUPPORTED
    poor = find(verdicts, "11 GEM", "final")
    assert poor.estimate == pytest.approx((500 - RANDOM) / (ORACLE - RANDOM))
    assert poor.verdict == SUPPORTED  # 0.52 < 0.6: GEM performs poorly


def test_one_run_cannot_be_resolved(verdicts: list) -> None:
    v = find(verdicts, "9", "final")
    assert v.verdict == f"{UNRESOLVED}: one run of apd" and np.isnan(v.low)


def test_clos_must_beat_every_rival(verdicts: list) -> None:
    """6c is an intersection-union test over the paper's other methods: CLOS (P 1500) beats
    each with runs to resample, but APD (P 1500, one run) leaves it open, and binds."""
    v = find(verdicts, "6c", "final")
    assert "each of sac/l2/ewc/agem/gem/er/apd" in v.test and v.test.endswith("shown: apd")
    assert v.verdict == f"{UNRESOLVED}: one run of apd"
    assert find(verdicts, "6a", "final").verdict == SUPPORTED


def test_earlier_tasks_kept_high(verdicts: list) -> None:
    er = find(verdicts, "7 ER, APD and CLOS", test="(er)")
    assert er.estimate == pytest.approx(1400) and er.verdict == SUPPORTED


def test_variation_counts_ups_and_downs_not_steady_forgetting(verdicts: list) -> None:
    """CLOS's task 0 goes 1500, 1200, 900, 1200, 1500 (finals and halfway periodic
    evaluations): total variation 1200, net change 0, 4 steps: 300; task 1 is flat. ER's
    steady decline counts 0."""
    v = find(verdicts, "8 CLOS is less stable than ER", test="variation")
    assert v.estimate == pytest.approx(300 / 2) and v.verdict == SUPPORTED


def test_order_robustness_is_an_equivalence_test(verdicts: list) -> None:
    """SAC: P 300 forward, 700 reverse, seeds ±10: the pair's Welch interval lies wholly above
    the ±0.1 × 2300 margin (shown as a contrast: the paper claims nothing of SAC). ER: equal
    order means but ±300 seeds: the interval spans the margin, so not resolvable — no order
    effect is not the same as shown robust. CLOS: equal means, tight seeds: robust."""
    sac = find(verdicts, "10 SAC", "final")
    _, low, high = metrics.welch_interval((p_final("sac"), SAC_REVERSE[-1].mean()
                                           + 10 * OFFSETS), (1.0, -1.0))
    assert sac.estimate == pytest.approx(-400 / 2300)
    assert sac.test.endswith("forward − reverse, its 95 % interval")
    assert (sac.low, sac.high) == pytest.approx((low / 2300, high / 2300))
    assert sac.verdict == f"{CONTRAST}: {CONTRADICTED}"
    er = find(verdicts, "10 ER", "final")
    assert er.estimate == pytest.approx(0.0) and er.verdict == UNRESOLVED
    clos = find(verdicts, "10 CLOS", "final")  # the same P on both orders, seeds ±5
    assert clos.estimate == pytest.approx(0.0) and clos.verdict == SUPPORTED
    assert find(verdicts, "10 APD is robust", "final").verdict == (
        f"{UNRESOLVED}: fewer than two orders")
    for other in ("ER", "CLOS", "SAC"):  # always shown, even when it cannot be decided
        v = find(verdicts, f"10 APD is more robust to the order than {other}", "final")
        assert v.verdict == UNRESOLVED


def test_order_equivalence_is_two_one_sided_tests_at_5_percent(url: str) -> None:
    """Equal order means, seeds ±115 on each: the pair's 90 % Welch interval (±200 at 4
    degrees of freedom) lies inside the ±230 margin, its 95 % one (±261) does not. Two
    one-sided tests at 5 % each are the 90 % interval: robust, where requiring the 95 %
    interval inside would test at 2.5 % and call it not resolvable."""
    pair = (p_final("apd")[:1] + TOST_SPREAD * OFFSETS,) * 2
    assert metrics.welch_interval(pair, (1.0, -1.0), confidence=0.90)[2] < 230
    assert metrics.welch_interval(pair, (1.0, -1.0))[2] > 230
    verdicts = claims_table(load_results(url, "tost")).verdicts
    assert find(verdicts, "10 APD is robust", "final").verdict == SUPPORTED


def test_section7_groups(verdicts: list) -> None:
    """§7's groups: the paper's methods (APD has one run), and the registry's categories as
    far as the experiment has them (no MAS here; CLOS in neither)."""
    paper = find(verdicts, "12 memory/expansion beat regularisation/gradient (the paper's",
                 "final")
    assert paper.test == "mean P(er/apd) − mean P(l2/ewc/agem/gem) > 0"
    assert paper.verdict == f"{UNRESOLVED}: one run of apd"
    registry = find(verdicts, "12 memory/expansion beat regularisation/gradient (the regis",
                    "final")
    assert "mas" not in registry.test and "clos" not in registry.test


def test_missing_methods_say_which(url: str) -> None:
    table = claims_table(load_results(url, "partial"))
    by_claim = {(v.claim, v.basis): v for v in table.verdicts}
    assert by_claim[("4 GEM beats A-GEM", "final")].verdict == (
        f"{UNRESOLVED}: no complete runs of gem")
    assert by_claim[("9 APD does well", "final")].verdict == (
        f"{UNRESOLVED}: no complete runs of apd")
    er = [v for v in table.verdicts if v.claim.startswith("5 ER")]
    assert len(er) == 2 and all(v.verdict == f"{UNRESOLVED}: no complete runs of oracle"
                                for v in er)
    assert find(table.verdicts, "1a").verdict == SUPPORTED


def test_one_task_runs_have_no_earlier_tasks(url: str) -> None:
    table = claims_table(load_results(url, "single"))
    assert find(table.verdicts, "1b").verdict == f"{UNRESOLVED}: undefined with K = 1"
    assert find(table.verdicts, "1a").verdict == SUPPORTED  # 1001 > 900


def test_unknown_order_and_no_lifelong_runs(url: str) -> None:
    with pytest.raises(ReportError, match="orders: forward, reverse"):
        claims_table(load_results(url, "grid"), "shuffled")
    with pytest.raises(ReportError, match="no lifelong runs"):
        claims_table(load_results(url, "reference-only"))


def test_cli_json_and_one_line_errors(url: str) -> None:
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
    table = runner.invoke(cli, ["report", "--table", "--db", url, "--experiment",
                                "reference-only"])
    assert isinstance(table.exception, UserError)
    assert str(table.exception) == ("experiment 'reference-only' has only reference runs; read "
                                    "them with --learning, --calibrate or --fig learning")
