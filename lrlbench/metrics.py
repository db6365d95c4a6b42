"""Lifelong-learning metrics on a run's performance matrix, and their summaries across runs.

Conventions. `p` has shape (..., K, K): p[i, j] is the mean evaluation return on the task at
position j of the run's order after training position i (0-based), so the last row, p[K−1], is
the end of training. Leading dimensions are runs; every per-run function maps (..., K, K) to
(...), so a stack of runs is scored in one call. `initial` (..., K) holds b_j, the return
before any training (the "initial" evaluations). Formulas: docs/metrics.md.

- P_final = mean_j p[K−1, j] (Yang et al.'s Table 1; Lopez-Paz & Ranzato's ACC on returns).
- P_best = the highest mean over all K tasks at any one evaluation point: a post-hoc choice
  of checkpoint, as the paper's authors made; never a held-out one.
- BWT = 1/(K−1) Σ_{j<K−1} (p[K−1, j] − p[j, j]): negative when training later tasks hurt.
- Zero-shot FWT = 1/(K−1) Σ_{j≥1} (p[j−1, j] − b_j): what tasks 0..j−1 gave task j before its
  own training, against the untrained policy (Lopez-Paz & Ranzato's FWT).
- Continual World's FT_i = (AUC_i − AUC_i^ref)/(1 − AUC_i^ref), on normalised curves.
- Forgetting, two measures (`FORGETTING_MEASURES`). "max" (default; Chaudhry et al., ECCV
  2018): F_j = max_{j≤l<K−1} p[l, j] − p[K−1, j], the drop from the best the task ever was
  once trained, averaged over the K−1 earlier tasks. "cw" (Continual World, Wołczyk et al.
  2021): F_j = p[j, j] − p[K−1, j], the drop from the end of the task's own training,
  averaged over all K (the last counting 0). Only "max" adds to BWT: the mean of the "cw"
  F_j over the earlier tasks is −BWT.
- Final success = mean_j success[K−1, j] (success rates in [0, 1]).

With K = 1 there is no earlier or later task: BWT, FWT and forgetting are NaN (not 0, which
would read as "measured: no transfer").

Across runs: mean, sample std (ddof = 1; NaN for a single run), and the interquartile mean,
performance profiles, probability of improvement and optimality gap with stratified-bootstrap
confidence intervals as in rliable (Agarwal et al., NeurIPS 2021), implemented here because
rliable 1.2.0 does not import with this project's pandas (its arch < 8 dependency fails).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

BOOTSTRAP_REPS = 2_000
CONFIDENCE = 0.95


def _check_square(p: np.ndarray) -> int:
    if p.ndim < 2 or p.shape[-1] != p.shape[-2]:
        raise ValueError(f"expected a (..., K, K) matrix, got shape {p.shape}")
    return p.shape[-1]


def backward_transfer(p: np.ndarray) -> np.ndarray:
    """BWT: (..., K, K) → (...); NaN for K = 1."""
    k = _check_square(p)
    if k == 1:
        return np.full(p.shape[:-2], np.nan)
    diagonal = np.diagonal(p, axis1=-2, axis2=-1)[..., :-1]
    return (p[..., -1, :-1] - diagonal).mean(axis=-1)


def zero_shot_transfer(p: np.ndarray, initial: np.ndarray) -> np.ndarray:
    """Zero-shot FWT against the untrained policy: (..., K, K), b (..., K) → (...); NaN for
    K = 1. Not Continual World's FT, which compares training curves (`cw_forward_transfer`)."""
    k = _check_square(p)
    if initial.shape != p.shape[:-1]:
        raise ValueError(f"initial must have shape {p.shape[:-1]}, got {initial.shape}")
    if k == 1:
        return np.full(p.shape[:-2], np.nan)
    above_diagonal = np.diagonal(p, offset=1, axis1=-2, axis2=-1)  # p[j−1, j], j = 1..K−1
    return (above_diagonal - initial[..., 1:]).mean(axis=-1)


FORGETTING_MEASURES = ("max", "cw")  # Chaudhry et al.'s (the default), Continual World's


def forgetting(p: np.ndarray, measure: str = "max") -> np.ndarray:
    """Per earlier task j < K−1, (..., K, K) → (..., K−1), empty for K = 1: "max",
    F_j = max_{j≤l<K−1} p[l, j] − p[K−1, j]; "cw", F_j = p[j, j] − p[K−1, j] (≤ "max").
    A NaN anywhere in p[j..K−2, j] makes the "max" F_j NaN (complete runs have none)."""
    k = _check_square(p)
    if measure not in FORGETTING_MEASURES:
        raise ValueError(f"measure must be one of {FORGETTING_MEASURES}, got {measure!r}")
    if measure == "cw":
        return np.diagonal(p, axis1=-2, axis2=-1)[..., :-1] - p[..., -1, :-1]
    trained = np.arange(k - 1)[:, None] >= np.arange(k - 1)[None, :]  # rows l ≥ column j
    best = np.where(trained, p[..., :-1, :-1], -np.inf).max(axis=-2, initial=-np.inf)
    return best - p[..., -1, :-1]


def mean_forgetting(p: np.ndarray, measure: str = "max") -> np.ndarray:
    """Mean forgetting, (..., K, K) → (...), NaN for K = 1: "max" over the K−1 earlier tasks
    (Chaudhry et al.), "cw" over all K with the last counting 0 (Continual World)."""
    f = forgetting(p, measure)
    if f.shape[-1] == 0:
        return np.full(p.shape[:-2], np.nan)
    return f.sum(axis=-1) / (f.shape[-1] + (measure == "cw"))


def best_performance(points: np.ndarray) -> np.ndarray:
    """P_best (post hoc): returns at n evaluation points (..., n, K) → (...), the highest mean
    over the K tasks among points where all K were evaluated; NaN where there is none."""
    whole = ~np.isnan(points).any(axis=-1)
    means = np.where(whole, np.nan_to_num(points).mean(axis=-1), -np.inf).max(axis=-1)
    return np.where(np.isfinite(means), means, np.nan)


@dataclass(frozen=True)
class RunMetrics:
    """The transfer metrics of a stack of runs; each field has the stack's shape (...). P and
    success are read from the last row (`report.frames.Results.final_rows`), which the
    multitask upper bound's single-row p also has."""

    bwt: np.ndarray
    fwt: np.ndarray  # zero-shot FWT against the initial evaluation
    forgetting: np.ndarray


def run_metrics(p: np.ndarray, initial: np.ndarray, *,
                forgetting_measure: str = "max") -> RunMetrics:
    """All transfer metrics at once: p (..., K, K), initial (..., K)."""
    return RunMetrics(backward_transfer(p), zero_shot_transfer(p, initial),
                      mean_forgetting(p, forgetting_measure))


@dataclass(frozen=True)
class Summary:
    """A metric across n runs; std is NaN when n < 2 (one run has no spread to estimate)."""

    mean: float
    std: float
    n: int


def summarise(values: np.ndarray) -> Summary:
    """Mean and sample std (ddof = 1) of one value per run, shape (n,)."""
    values = np.asarray(values, dtype=float)
    if values.ndim != 1 or values.size == 0:
        raise ValueError(f"expected one value per run, shape (n,) with n ≥ 1; got {values.shape}")
    std = float(values.std(ddof=1)) if values.size > 1 else float("nan")
    return Summary(float(values.mean()), std, int(values.size))


def iqm(scores: np.ndarray) -> np.ndarray:
    """Interquartile mean along the last axis: (..., n) → (...).

    The mean of the sorted values after cutting floor(n/4) from each end, as
    scipy.stats.trim_mean(x, 0.25), which rliable uses.
    """
    n = scores.shape[-1]
    if n == 0:
        raise ValueError("iqm of no values")
    cut = n // 4
    return np.sort(scores, axis=-1)[..., cut:n - cut].mean(axis=-1)


def iqm_with_ci(scores: np.ndarray, *, reps: int = BOOTSTRAP_REPS, seed: int = 0,
                confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """IQM of a (runs, strata) score matrix and its stratified-bootstrap percentile interval.

    The IQM pools every score (rliable's aggregate over runs × tasks). Each bootstrap replicate
    resamples, with replacement, the runs of each stratum (column) separately, so every task
    keeps its weight and only the run-to-run spread is resampled; NaN marks a run missing from
    a stratum. `np.random.default_rng(seed)` makes the interval reproducible. Returns
    (iqm, low, high); low and high are NaN when no stratum has two runs (nothing to resample).
    """
    scores = np.asarray(scores, dtype=float)
    if scores.ndim != 2:
        raise ValueError(f"expected a (runs, strata) matrix, got shape {scores.shape}")
    strata = [column[~np.isnan(column)] for column in scores.T]
    strata = [s for s in strata if s.size]
    if not strata:
        raise ValueError("iqm of no values")
    point = float(iqm(np.concatenate(strata)))
    if max(s.size for s in strata) < 2:
        return point, float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    resampled = np.concatenate([s[rng.integers(0, s.size, size=(reps, s.size))] for s in strata],
                               axis=1)
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(iqm(resampled), [tail, 100 - tail])
    return point, float(low), float(high)


# -- learning curves: the reference runs and Continual World's forward transfer -------------


def first_crossing(steps: np.ndarray, values: np.ndarray, threshold: float) -> np.ndarray:
    """The first step at which a curve reaches `threshold` (value ≥ threshold): steps and
    values (..., n), sorted by step, NaN-padded → (...); NaN where it never does."""
    reached = values >= threshold  # NaN compares False
    first = np.where(reached.any(axis=-1), reached.argmax(axis=-1), -1)
    picked = np.take_along_axis(steps.astype(float), np.maximum(first, 0)[..., None], -1)[..., 0]
    return np.where(first >= 0, picked, np.nan)


def normalise(values: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """(values − low) / (high − low), clipped to [0, 1] so a curve is a fraction of what the
    references span (and 1 − AUC^ref ≥ 0); NaN where high ≤ low (no span to measure in)."""
    span = np.asarray(high, float) - np.asarray(low, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.clip((values - low) / span, 0.0, 1.0)
    return np.where(span > 0, out, np.nan)


def normalised_auc(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Area under y(t) divided by the span of t (trapezoids): (..., n) → (...), so a constant
    curve has its value as AUC. NaN-padded points are left out; NaN with fewer than 2 points."""
    dt = np.diff(t, axis=-1)
    area = dt * (y[..., 1:] + y[..., :-1]) / 2
    valid = ~np.isnan(area)
    span = np.where(valid, dt, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(span > 0, np.where(valid, area, 0.0).sum(axis=-1) / span, np.nan)


def cw_forward_transfer(auc: np.ndarray, auc_ref: np.ndarray) -> np.ndarray:
    """Continual World's FT_i = (AUC_i − AUC_i^ref) / (1 − AUC_i^ref), elementwise; NaN where
    the reference already scores 1 over the whole span (nothing left to transfer)."""
    auc_ref = np.asarray(auc_ref, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(auc_ref < 1, (auc - auc_ref) / (1 - auc_ref), np.nan)


# -- rliable's comparisons (on (runs, tasks) score matrices) ------------------------------


def performance_profile(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """Run-score distribution: the fraction of (run, task) scores above each τ:
    scores (..., runs, tasks), taus (m,) → (..., m)."""
    flat = scores.reshape(*scores.shape[:-2], -1)
    return (flat[..., None, :] > np.asarray(taus, float)[:, None]).mean(axis=-1)


def optimality_gap(scores: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """Mean shortfall from γ, max(γ − score, 0), over runs and tasks: (..., runs, tasks) → (...)."""
    return np.maximum(gamma - scores, 0.0).mean(axis=(-2, -1))


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y): the mean over tasks of the Mann–Whitney U statistic / (n·m), a tie counting
    ½: x (..., n, tasks), y (..., m, tasks) → (...)."""
    a, b = x[..., :, None, :], y[..., None, :, :]
    return ((a > b) + 0.5 * (a == b)).mean(axis=(-3, -2)).mean(axis=-1)


def _resample(scores: np.ndarray, rng: np.random.Generator, reps: int) -> np.ndarray:
    """(runs, tasks) → (reps, runs, tasks): runs drawn with replacement within each task."""
    n, t = scores.shape
    return scores[rng.integers(0, n, size=(reps, n, t)), np.arange(t)]


def bootstrap_ci(statistic: Callable[..., np.ndarray], *scores: np.ndarray,
                 reps: int = BOOTSTRAP_REPS, seed: int = 0, confidence: float = CONFIDENCE
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A statistic of one or more (runs, tasks) score matrices and its stratified-bootstrap
    percentile interval: each matrix's runs resampled within each task, independently of the
    other matrices. `statistic` takes (..., runs, tasks) arrays and maps them to (..., *out).
    Returns (point, low, high); low and high NaN when no matrix has two runs."""
    scores = tuple(np.asarray(s, float) for s in scores)
    if any(s.ndim != 2 or s.size == 0 or np.isnan(s).any() for s in scores):
        raise ValueError("expected complete (runs, tasks) score matrices")
    point = np.asarray(statistic(*scores), float)
    if max(s.shape[0] for s in scores) < 2:
        return point, np.full_like(point, np.nan), np.full_like(point, np.nan)
    rng = np.random.default_rng(seed)
    samples = np.asarray(statistic(*(_resample(s, rng, reps) for s in scores)), float)
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(samples, [tail, 100 - tail], axis=0)
    return point, low, high


def welch_interval(samples: Sequence[np.ndarray], weights: Sequence[float], *,
                   confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """Σ w_i · mean(x_i) over independent samples (one value per run) and its
    Welch–Satterthwaite t interval: (point, low, high). A difference of two means is weights
    (1, −1). Unlike a percentile bootstrap, the t interval keeps its coverage with three runs
    a side. low and high are NaN when a sample has fewer than two values; equal to the point
    when every sample is constant."""
    from scipy import stats  # here: it takes a third of a second to import

    xs = [np.asarray(x, float) for x in samples]
    if len(xs) != len(weights) or not xs:
        raise ValueError(f"expected one weight per sample, got {len(weights)} for {len(xs)}")
    point = float(sum(w * x.mean() for w, x in zip(weights, xs, strict=True)))
    if min(x.size for x in xs) < 2:
        return point, math.nan, math.nan
    parts = [w * w * x.var(ddof=1) / x.size for w, x in zip(weights, xs, strict=True)]
    variance = sum(parts)
    if variance == 0:
        return point, point, point
    dof = variance ** 2 / sum(v * v / (x.size - 1) for v, x in zip(parts, xs, strict=True))
    half = float(stats.t.ppf(0.5 + confidence / 2, dof)) * math.sqrt(variance)
    return point, point - half, point + half


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's ρ: the Pearson correlation of the ranks (ties get their mean rank); NaN for
    fewer than two pairs or a constant ordering."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"expected two equal-length vectors, got {x.shape} and {y.shape}")
    if x.size < 2:
        return float("nan")
    rx, ry = _ranks(x), _ranks(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denominator = np.sqrt((rx ** 2).sum() * (ry ** 2).sum())
    return float((rx * ry).sum() / denominator) if denominator > 0 else float("nan")


def _ranks(v: np.ndarray) -> np.ndarray:
    """1-based ranks, tied values sharing the mean of their ranks."""
    order = np.argsort(v, kind="stable")
    ranks = np.empty(v.size)
    ranks[order] = np.arange(1, v.size + 1)
    for value in np.unique(v):
        tied = v == value
        ranks[tied] = ranks[tied].mean()
    return ranks
