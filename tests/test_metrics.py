"""The metric definitions against hand computations on small matrices."""

from __future__ import annotations

import numpy as np
import pytest

from lrlbench import metrics

# p[i, j]: return on task j after training task i.
P = np.array([[10.0, 0.0, 0.0],
              [4.0, 20.0, 2.0],
              [3.0, 6.0, 30.0]])
B = np.array([-1.0, -2.0, -3.0])  # before any training
SUCCESS = np.array([[1.0, 0.0, 0.0],
                    [0.5, 1.0, 0.0],
                    [0.0, 0.5, 1.0]])


def test_hand_computed_3x3() -> None:
    # BWT: ((3 − 10) + (6 − 20)) / 2
    assert metrics.backward_transfer(P) == pytest.approx(-10.5)
    # FWT: ((p[0,1] − b1) + (p[1,2] − b2)) / 2 = ((0 + 2) + (2 + 3)) / 2
    assert metrics.zero_shot_transfer(P, B) == pytest.approx(3.5)
    np.testing.assert_allclose(metrics.forgetting(P, "cw"), [10 - 3, 20 - 6])
    np.testing.assert_allclose(metrics.forgetting(P), [10 - 3, 20 - 6])  # none rose later
    assert metrics.mean_forgetting(P) == pytest.approx(10.5)  # no task rose after its own


def test_no_forgetting_and_pure_transfer() -> None:
    """An upper-triangular improvement pattern: nothing forgotten, every task helped by 5."""
    p = np.array([[1.0, 5.0, 5.0], [1.0, 2.0, 5.0], [1.0, 2.0, 3.0]])
    assert metrics.backward_transfer(p) == 0.0
    assert metrics.mean_forgetting(p) == 0.0
    assert metrics.zero_shot_transfer(p, np.zeros(3)) == pytest.approx(5.0)


def test_stacks_of_runs_score_each_run() -> None:
    stack = np.stack([P, P + 1.0])
    run = metrics.run_metrics(stack, np.stack([B, B]))
    np.testing.assert_allclose(run.bwt, [-10.5, -10.5])
    np.testing.assert_allclose(run.fwt, [3.5, 4.5])  # same b, every p one higher
    np.testing.assert_allclose(run.forgetting, [10.5, 10.5])


def test_single_task_transfer_is_undefined() -> None:
    p = np.array([[7.0]])
    run = metrics.run_metrics(p, np.array([0.0]))
    assert np.isnan(run.bwt) and np.isnan(run.fwt) and np.isnan(run.forgetting)
    assert metrics.forgetting(p).shape == (0,) and metrics.forgetting(p, "max").shape == (0,)


def test_shapes_checked() -> None:
    with pytest.raises(ValueError, match=r"\(\.\.\., K, K\)"):
        metrics.backward_transfer(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="initial must have shape"):
        metrics.zero_shot_transfer(P, np.zeros(2))


def test_summary_std_is_sample_std_and_undefined_for_one_run() -> None:
    s = metrics.summarise(np.array([13.0, 55 / 3]))
    assert s.mean == pytest.approx((13 + 55 / 3) / 2)
    assert s.std == pytest.approx(abs(13 - 55 / 3) / np.sqrt(2))  # ddof = 1
    assert s.n == 2
    one = metrics.summarise(np.array([4.0]))
    assert one.mean == 4.0 and np.isnan(one.std) and one.n == 1


def test_iqm_trims_a_quarter_from_each_end() -> None:
    assert metrics.iqm(np.array([3.0, 5, 6, 10, 30, 40])) == pytest.approx((5 + 6 + 10 + 30) / 4)
    assert metrics.iqm(np.array([1.0, 2, 3])) == pytest.approx(2.0)  # 3 // 4 = 0 cut
    assert metrics.iqm(np.array([0.0, 1, 2, 3, 100, -100, 4, 5])) == pytest.approx(2.5)


def test_bootstrap_resamples_within_strata() -> None:
    """Runs agree within each task, tasks differ: a stratified bootstrap has nothing to vary,
    while pooling the runs across tasks would (a pooled resample can draw four 10s)."""
    scores = np.array([[0.0, 10.0], [0.0, 10.0]])
    assert metrics.iqm_with_ci(scores, reps=500) == (5.0, 5.0, 5.0)


def test_bootstrap_interval_is_reproducible_and_brackets_the_iqm() -> None:
    scores = np.random.default_rng(1).normal(0, 1, size=(12, 4))
    first = metrics.iqm_with_ci(scores, reps=800, seed=3)
    assert first == metrics.iqm_with_ci(scores, reps=800, seed=3)
    assert first != metrics.iqm_with_ci(scores, reps=800, seed=4)
    point, low, high = first
    assert low < point < high
    assert point == pytest.approx(metrics.iqm(scores.ravel()))
    # 12 standard-normal runs per task: the IQM's spread is about 1/sqrt(48); 95 % ≈ ±2 σ.
    assert 0.2 < high - low < 1.0


def test_bootstrap_missing_runs_and_single_run() -> None:
    scores = np.array([[1.0, np.nan], [3.0, 8.0]])  # task 2 has one run only
    point, low, high = metrics.iqm_with_ci(scores, reps=200)
    assert point == pytest.approx(metrics.iqm(np.array([1.0, 3.0, 8.0])))
    assert low <= point <= high
    point, low, high = metrics.iqm_with_ci(np.array([[1.0, 2.0, 3.0]]))
    assert point == 2.0 and np.isnan(low) and np.isnan(high)


# -- issue 15: P_best, both forgettings, curves, Continual World's FT, rliable's comparisons --


def test_forgetting_chaudhry_and_continual_world() -> None:
    # Task 0 peaks after task 1 (12 > 10), then ends at 3: Chaudhry's F_0 = 12 − 3 = 9, from
    # the best it ever was once trained; Continual World's F_0 = 10 − 3 = 7, from the end of
    # its own training. Task 1: 20 − 6 = 14 both ways. Zero-shot rows (l < j) never count:
    # p[0, 1] = 25 comes before task 1 was trained.
    p = np.array([[10.0, 25.0, 0.0],
                  [12.0, 20.0, 2.0],
                  [3.0, 6.0, 30.0]])
    np.testing.assert_allclose(metrics.forgetting(p, "max"), [9, 14])
    np.testing.assert_allclose(metrics.forgetting(p, "cw"), [7, 14])
    assert metrics.mean_forgetting(p) == pytest.approx(23 / 2)  # over the K−1 earlier tasks
    assert metrics.mean_forgetting(p, "cw") == pytest.approx(21 / 3)  # over all K, last 0
    # Continual World's mean over the earlier tasks would be −BWT: nothing Table 1 lacks
    assert metrics.forgetting(p, "cw").mean() == pytest.approx(-metrics.backward_transfer(p))
    stack = np.stack([p, P])
    np.testing.assert_allclose(metrics.mean_forgetting(stack), [11.5, 10.5])
    assert np.isnan(metrics.mean_forgetting(np.array([[1.0]]), "cw"))
    with pytest.raises(ValueError, match="measure must be one of"):
        metrics.mean_forgetting(P, "earlier")


def test_best_performance_skips_points_missing_a_task() -> None:
    points = np.array([[[1.0, 3.0], [10.0, np.nan], [4.0, 4.0], [0.0, 2.0]],
                       [[np.nan, np.nan], [np.nan, 1.0], [np.nan, np.nan], [5.0, -1.0]]])
    np.testing.assert_allclose(metrics.best_performance(points), [4.0, 2.0])
    assert np.isnan(metrics.best_performance(np.full((3, 2), np.nan)))


def test_first_crossing() -> None:
    steps = np.array([[0, 10, 20, 30], [0, 10, 20, 30]])
    values = np.array([[0.0, 899.0, 900.0, 950.0], [0.0, 5.0, np.nan, np.nan]])
    out = metrics.first_crossing(steps, values, 900.0)
    assert out[0] == 20 and np.isnan(out[1])


def test_normalise_and_auc_by_hand() -> None:
    np.testing.assert_allclose(metrics.normalise(np.array([-100.0, 0.0, 450.0, 2000.0]),
                                                 np.array(-100.0), np.array(900.0)),
                               [0.0, 0.1, 0.55, 1.0])
    assert np.isnan(metrics.normalise(np.array([1.0]), np.array(5.0), np.array(5.0))[0])
    # trapezoids over t = 0, .5, 1 of y = 0, 1, 1: (0.25 + 0.5) / 1
    assert metrics.normalised_auc(np.array([0, .5, 1.0]), np.array([0, 1, 1.0])) == 0.75
    # NaN padding left out; a constant curve has its value as AUC
    assert metrics.normalised_auc(np.array([0, 1.0, np.nan]), np.array([.3, .3, np.nan])) == (
        pytest.approx(0.3))
    assert np.isnan(metrics.normalised_auc(np.array([0.0]), np.array([1.0])))


def test_cw_forward_transfer_by_hand() -> None:
    # (0.75 − 0.5) / (1 − 0.5) = 0.5; worse than the reference: (0.2 − 0.6) / 0.4 = −1
    np.testing.assert_allclose(metrics.cw_forward_transfer(np.array([0.75, 0.2]),
                                                           np.array([0.5, 0.6])), [0.5, -1.0])
    assert np.isnan(metrics.cw_forward_transfer(np.array(0.9), np.array(1.0)))


SCORES_X = np.array([[0.2, 0.9], [0.6, 1.0], [0.4, 0.5]])  # 3 runs × 2 tasks
SCORES_Y = np.array([[0.4, 0.5], [0.1, 0.7]])


def test_performance_profile_and_optimality_gap_by_hand() -> None:
    # scores 0.2 0.9 0.6 1.0 0.4 0.5: above 0.45 → 4/6, above 0.95 → 1/6, above 0 → 1
    np.testing.assert_allclose(metrics.performance_profile(SCORES_X, np.array([0.0, .45, .95])),
                               [1.0, 4 / 6, 1 / 6])
    # shortfalls from 1: .8 .1 .4 0 .6 .5 → 2.4 / 6
    assert metrics.optimality_gap(SCORES_X) == pytest.approx(0.4)
    assert metrics.optimality_gap(SCORES_X, gamma=0.5) == pytest.approx((0.3 + 0.1) / 6)


def test_probability_of_improvement_by_hand() -> None:
    # task 0: x 0.2 0.6 0.4 vs y 0.4 0.1 → pairs won 1 + 2 + 1.5 (a tie at 0.4) = 4.5 of 6
    # task 1: x 0.9 1.0 0.5 vs y 0.5 0.7 → 2 + 2 + 0.5 = 4.5 of 6
    assert metrics.probability_of_improvement(SCORES_X, SCORES_Y) == pytest.approx(0.75)
    assert metrics.probability_of_improvement(SCORES_Y, SCORES_X) == pytest.approx(0.25)


def test_stratified_bootstrap_ci_of_comparisons() -> None:
    point, low, high = metrics.bootstrap_ci(metrics.probability_of_improvement, SCORES_X,
                                            SCORES_Y, reps=500, seed=1)
    assert float(point) == pytest.approx(0.75) and low <= point <= high and low < high
    profile, low, high = metrics.bootstrap_ci(
        lambda s: metrics.performance_profile(s, np.array([0.45])), SCORES_X, reps=300)
    assert profile.shape == low.shape == (1,) and low[0] <= profile[0] <= high[0]
    # runs agree within each task: nothing varies under a stratified resample
    same = np.array([[0.0, 1.0], [0.0, 1.0]])
    assert metrics.bootstrap_ci(metrics.optimality_gap, same, reps=100)[1:] == (0.5, 0.5)
    _, low, high = metrics.bootstrap_ci(metrics.optimality_gap, SCORES_X[:1])
    assert np.isnan(low) and np.isnan(high)


def test_spearman_by_hand() -> None:
    assert metrics.spearman(np.array([1.0, 2, 3]), np.array([10.0, 20, 30])) == pytest.approx(1)
    assert metrics.spearman(np.array([1.0, 2, 3]), np.array([3.0, 2, 1])) == pytest.approx(-1)
    # ranks x 1 2 3 4, y 1 3 2 4: d² = 0 1 1 0 → 1 − 6·2 / (4·15) = 0.8
    assert metrics.spearman(np.array([1.0, 2, 3, 4]), np.array([1.0, 3, 2, 4])) == (
        pytest.approx(0.8))
    # a tie: y ranks 1.5 1.5 3 against 1 2 3 → Pearson of the ranks = √3/2
    assert metrics.spearman(np.array([1.0, 2, 3]), np.array([5.0, 5, 9])) == (
        pytest.approx(3 ** .5 / 2))
    assert np.isnan(metrics.spearman(np.array([1.0]), np.array([2.0])))
