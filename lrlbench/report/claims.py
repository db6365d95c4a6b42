"""The paper's claims (Yang et al. 2021, §6.3 and §7) as tests on an experiment's runs.

Each claim becomes one or more statistics of the complete runs, each with a bootstrap 95 %
interval (every method's runs, or every (method, order)'s runs, resampled on their own) and a
decision rule fixed before any reference grid existed (2026-12-15, see docs/results.md):

* **supported** where the interval lies wholly on the claimed side of the claim's bound (0 for
  "X beats Y"), **contradicted** where it lies wholly on the other side, and **not resolvable
  at this scale** where it contains the bound (or a method has one run, or none);
* "does well" / "poor" means a *normalised* P, (P − P_random) / (P_oracle − P_random), above
  or below `GOOD` = 0.6: in the paper's own Table 1 the methods it calls good (ER 0.67,
  APD 0.87, CLOS 0.93) lie above it and those it calls poor (GEM 0.54, EWC 0.22, A-GEM 0.21)
  below, so the bound reads the paper's words, not its numbers;
* "robust to the task order" means the spread of a method's per-order mean P (max − min) is
  below `ROBUST` = 0.1 of the random-to-oracle range;
* "less stable" compares the *variation* along training — per run, the mean absolute change
  of an already-trained task's return from one evaluation to the next, averaged over tasks —
  and the gap P_best − P_final (what saving several policies and picking the best buys).

Claims about P are tested on P_final and on P_best (each run's best evaluation point, post hoc,
as the authors chose checkpoints): the answer may depend on that protocol choice. Claims 1–8
and 10–11 use one order (the experiment's first, or `order_id`); claim 9 every order.
P_random and P_oracle are the means of those runs' P_final in the same selection (not
resampled: the intervals hold them fixed).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from lrlbench import metrics
from lrlbench.report.frames import MULTITASK, REFERENCE_RUN, ReportError, Results
from lrlbench.report.learning import THRESHOLD
from lrlbench.report.render import number

GOOD = 0.6  # normalised P that counts as "does well" (see the module docstring)
ROBUST = 0.1  # order spread of P, as a fraction of the random-to-oracle range
SUPPORTED, CONTRADICTED, UNRESOLVED = "supported", "contradicted", "not resolvable"
UNTESTABLE = "not testable here"
PAPER_GOOD = ("er", "apd")  # §7: memory- and expansion-based methods do well ...
PAPER_POOR = ("l2", "ewc", "agem", "gem")  # ... regularisation- and gradient-based suffer
GOOD_CATEGORIES, POOR_CATEGORIES = ("memory", "expansion"), ("regularisation", "gradient")
HEADERS = ("claim", "test", "basis", "estimate [95 % CI]", "bound", "runs", "verdict")
BASES = ("final", "best")


@dataclass(frozen=True)
class Verdict:
    """One tested statistic of one claim."""

    claim: str  # "3a EWC does better than SAC"
    test: str  # what was computed, e.g. "P(ewc) − P(sac) > 0"
    basis: str  # final, best, or "" where P is not involved
    estimate: float
    low: float
    high: float
    bound: float
    runs: str  # "ewc 3, sac 3"
    verdict: str


@dataclass(frozen=True)
class ClaimsTable:
    experiment: str
    order_id: str
    verdicts: list[Verdict]
    notes: list[str]

    @property
    def title(self) -> str:
        return (f"experiment {self.experiment}: the paper's claims (§6.3, §7) tested on order "
                f"{self.order_id} (claim 9: every order)")

    @property
    def frame(self) -> pd.DataFrame:
        return pd.DataFrame([v.__dict__ for v in self.verdicts])

    def cells(self) -> list[list[str]]:
        out = []
        for v in self.verdicts:
            ci = "" if np.isnan(v.low) else f" [{number(v.low)}, {number(v.high)}]"
            out.append([v.claim, v.test, v.basis, f"{number(v.estimate)}{ci}",
                        number(v.bound), v.runs, v.verdict])
        return out


@dataclass(frozen=True)
class _Runs:
    """Per-run values of the selection, by method: P (final and best), the diagonal's mean,
    the earlier tasks' and the last task's final return, forgetting and variation."""

    values: dict[str, dict[str, np.ndarray]]  # statistic -> method -> (runs,)
    by_order: dict[str, dict[str, np.ndarray]]  # method -> order id -> P_final (runs,)
    categories: dict[str, str]  # method -> its category

    def get(self, statistic: str, method: str) -> np.ndarray:
        return self.values[statistic].get(method, np.zeros(0))


def claims_table(results: Results, order_id: str | None = None, *,
                 threshold: float = THRESHOLD, reps: int = metrics.BOOTSTRAP_REPS,
                 seed: int = 0) -> ClaimsTable:
    """Every claim's verdicts on the complete runs of `order_id` (default: the experiment's
    first order); a ReportError when that order has no complete run."""
    lifelong = results.jobs.method != REFERENCE_RUN
    orders = list(dict.fromkeys(results.jobs.order_id[lifelong]))
    if not orders:
        raise ReportError(f"experiment {results.experiment!r} has no lifelong runs to test "
                          f"the paper's claims on")
    order_id = order_id or orders[0]
    every = results.select(None).complete()
    one = every.select(None, order_id)  # a ReportError naming the orders if unknown
    runs = _per_run(one)
    spread = _per_run(every).by_order
    notes = [n for n in (one.exclusion_note(partial=False), one.provenance_note()) if n]
    tester = _Tester(runs, threshold, reps, seed)
    verdicts = [*tester.paper_claims(), *tester.order_claims(spread), *tester.section7()]
    notes += [f"verdict: {SUPPORTED} / {CONTRADICTED} where the 95 % bootstrap interval lies "
              f"wholly on the claimed / the other side of the bound, else {UNRESOLVED} (also "
              f"where a method has one run or none)",
              f"normalised P = (P − P_random) / (P_oracle − P_random); 'does well' ≥ {GOOD:g}, "
              f"'robust to the order' = order spread (max − min of per-order mean P, "
              f"normalised) < {ROBUST:g}",
              "variation: mean |change| of an already-trained task's return between "
              "consecutive evaluations, averaged over tasks; P best: each run's best evaluation "
              "point, chosen post hoc",
              f"{reps} bootstrap replicates, seed {seed}; each method's (claim 9: each "
              f"(method, order)'s) runs resampled on their own"]
    return ClaimsTable(results.experiment, order_id, verdicts, notes)


def _per_run(results: Results) -> _Runs:
    """The per-run statistics every claim is made of, for the complete runs of `results`."""
    finals = results.finals()
    last, _ = results.final_rows(finals)
    owner = results.jobs.method.to_numpy()
    lifelong = owner != MULTITASK
    k = finals.p.shape[-1]
    diagonal = np.diagonal(finals.p, axis1=-2, axis2=-1)
    per_run = {
        "final": last.mean(axis=-1),
        "best": metrics.best_performance(results.evaluation_points(finals)),
        "diagonal": np.where(lifelong, diagonal.mean(axis=-1), np.nan),
        "last": last[:, -1],
        "earlier": last[:, :-1].mean(axis=-1) if k > 1 else np.full(len(owner), np.nan),
        "forgetting": np.where(lifelong, metrics.mean_forgetting(finals.p), np.nan),
        "variation": _variation(results, finals.job_ids, k),
    }
    per_run["gap"] = per_run["best"] - per_run["final"]
    values = {name: {m: v[owner == m] for m in results.methods()} for name, v in per_run.items()}
    orders = results.jobs.order_id.to_numpy()
    by_order = {m: {o: per_run["final"][(owner == m) & (orders == o)]
                    for o in dict.fromkeys(orders[owner == m])} for m in results.methods()}
    return _Runs(values, by_order, {m: results.category(m) for m in results.methods()})


def _variation(results: Results, job_ids: np.ndarray, k: int) -> np.ndarray:
    """Per job: over tasks j < K−1, the mean |difference| between consecutive evaluations of
    task j from the end of its training on (its final evaluation, then every later periodic
    and final one), averaged over those tasks; NaN where no task has two such evaluations."""
    ev = results.evaluations
    later = (((ev.kind == "final") & (ev.i >= ev.j)) | ((ev.kind == "periodic") & (ev.i > ev.j)))
    ev = ev[later & (ev.j < k - 1)].sort_values(["job_id", "j", "x", "i"], kind="stable")
    steps = ev.groupby(["job_id", "j"]).mean_return.diff().abs()
    per_task = steps.groupby([ev.job_id, ev.j]).mean()
    per_job = per_task.groupby(level=0).mean()
    return per_job.reindex(job_ids).to_numpy(float)


class _Tester:
    """Turns per-run values into verdicts: one bootstrap interval per statistic."""

    def __init__(self, runs: _Runs, threshold: float, reps: int, seed: int) -> None:
        self.runs, self.threshold, self.reps, self.seed = runs, threshold, reps, seed
        random, oracle = runs.get("final", "random"), runs.get("final", "oracle")
        self.low = float(random.mean()) if random.size else np.nan
        self.span = float(oracle.mean()) - self.low if oracle.size and random.size else np.nan

    def test(self, claim: str, test: str, basis: str,
             samples: Sequence[tuple[str, np.ndarray]], statistic: Callable[..., np.ndarray],
             bound: float, side: str, *, needs_scale: bool = False) -> Verdict:
        """`statistic` of the samples' means (each (reps,) under the bootstrap) against
        `bound`; side '>' claims it is above, '<' below."""
        runs = ", ".join(f"{name} {len(x)}" for name, x in samples)
        missing = [name for name, x in samples if x.size == 0 or np.isnan(x).all()]
        if not samples:
            return Verdict(claim, test, basis, np.nan, np.nan, np.nan, bound, runs,
                           f"{UNRESOLVED}: no complete runs of such a method")
        if missing or (needs_scale and np.isnan(self.span)):
            absent = missing or [m for m in ("random", "oracle")
                                 if not self.runs.get("final", m).size]
            return Verdict(claim, test, basis, np.nan, np.nan, np.nan, bound, runs,
                           f"{UNRESOLVED}: no complete runs of {', '.join(absent)}")
        arrays = [x[~np.isnan(x)][:, None] for _, x in samples]
        point, low, high = (float(v) for v in metrics.bootstrap_ci(
            lambda *xs: statistic(*(x.mean(axis=(-2, -1)) for x in xs)), *arrays,
            reps=self.reps, seed=self.seed))
        if single := [name for (name, _), x in zip(samples, arrays, strict=True) if len(x) < 2]:
            low = high = np.nan  # one run has no spread: an interval would be too narrow
            verdict = f"{UNRESOLVED}: one run of {', '.join(single)}"
        elif (low > bound) if side == ">" else (high < bound):
            verdict = SUPPORTED
        elif (high < bound) if side == ">" else (low > bound):
            verdict = CONTRADICTED
        else:
            verdict = UNRESOLVED
        return Verdict(claim, test, basis, point, low, high, bound, runs, verdict)

    def difference(self, claim: str, a: str, b: str, side: str, statistic: str = "final",
                   label: str = "P") -> Verdict:
        """mean(a) − mean(b) of one per-run statistic, claimed above (side '>') or below 0."""
        basis = statistic if statistic in BASES else ""
        return self.test(claim, f"{label}({a}) − {label}({b}) {side} 0", basis,
                         [(a, self.runs.get(statistic, a)), (b, self.runs.get(statistic, b))],
                         lambda x, y: x - y, 0.0, side)

    def normalised(self, claim: str, method: str, side: str, basis: str) -> Verdict:
        """Normalised P of `method` against GOOD."""
        return self.test(claim, f"normalised P({method}) {side} {GOOD:g}", basis,
                         [(method, self.runs.get(basis, method))],
                         lambda x: (x - self.low) / self.span, GOOD, side, needs_scale=True)

    def paper_claims(self) -> list[Verdict]:
        """§6.3's claims about one order (1–8)."""
        t, out = self.threshold, []
        out.append(self.test("1a SAC only keeps the last task", f"last task's return(sac) > "
                             f"{t:g}", "", [("sac", self.runs.get("last", "sac"))],
                             lambda x: x, t, ">"))
        out.append(self.test("1b SAC only keeps the last task", f"earlier tasks' return(sac) < "
                             f"{t:g}", "", [("sac", self.runs.get("earlier", "sac"))],
                             lambda x: x, t, "<"))
        out.append(self.difference("1c earlier tasks stay slightly above random", "sac",
                                   "random", ">", "earlier", "earlier tasks' return"))
        for basis in BASES:
            out.append(self.difference("2a L2 does worse than SAC", "l2", "sac", "<", basis))
        out.append(self.difference("2b L2 impedes learning the current task", "l2", "sac", "<",
                                   "diagonal", "mean p[j, j]"))
        for basis in BASES:
            out.append(self.difference("3a EWC does better than SAC", "ewc", "sac", ">", basis))
        forgot = self.difference("3b EWC forgets much more than in supervised learning",
                                 "ewc", "sac", ">", "forgetting", "forgetting")
        out.append(Verdict(**{**forgot.__dict__, "verdict": f"{UNTESTABLE}: no supervised "
                              f"counterpart (EWC's forgetting against SAC's shown)"}))
        for basis in BASES:
            out.append(self.difference("4 GEM beats A-GEM", "gem", "agem", ">", basis))
        for basis in BASES:
            out.append(self.normalised("5 ER does well", "er", ">", basis))
        for basis in BASES:
            out.append(self.difference("6a CLOS beats A-GEM (gradient-based)", "clos", "agem",
                                       ">", basis))
            out.append(self.difference("6b CLOS beats GEM (gradient-based)", "clos", "gem", ">",
                                       basis))
            out.append(self._best_of_others("6c CLOS performs best of all methods", basis))
        for other in ("er", "apd"):
            out.append(self.difference(f"7 CLOS is less stable than {other.upper()}", "clos",
                                       other, ">", "variation", "variation"))
            out.append(self.difference(f"7 CLOS is less stable than {other.upper()}", "clos",
                                       other, ">", "gap", "P best − P final"))
        for basis in BASES:
            out.append(self.normalised("8 APD does well", "apd", ">", basis))
        return out

    def _best_of_others(self, claim: str, basis: str) -> Verdict:
        """CLOS against the lifelong method (other than CLOS and the references) with the
        highest mean P — chosen by its point estimate, so the test favours the rival."""
        rivals = {m: x for m, x in self.runs.values[basis].items()
                  if m not in ("clos", "oracle", "random", MULTITASK) and x.size}
        if not rivals:
            return self.difference(claim, "clos", "any other method", ">", basis)
        rival = max(rivals, key=lambda m: float(np.nanmean(rivals[m])))
        return self.difference(claim, "clos", rival, ">", basis)

    def order_claims(self, by_order: dict[str, dict[str, np.ndarray]]) -> list[Verdict]:
        """Claim 9: the methods that do well are robust to the order; APD the most."""
        out, spreads = [], {}
        for method in ("sac", "er", "clos", "apd"):
            per_order = by_order.get(method, {})
            samples = [(f"{method}/{o}", x) for o, x in per_order.items()]
            claim = f"9 {method.upper()} is robust to the task order"
            if len(samples) < 2:
                out.append(Verdict(claim, f"order spread({method}) < {ROBUST:g}", "final",
                                   np.nan, np.nan, np.nan, ROBUST,
                                   ", ".join(f"{n} {len(x)}" for n, x in samples),
                                   f"{UNRESOLVED}: fewer than two orders"))
                continue
            spreads[method] = samples
            out.append(self.test(claim, f"order spread({method}) < {ROBUST:g}", "final",
                                 samples, lambda *m: np.ptp(np.stack(m), axis=0) / self.span,
                                 ROBUST, "<", needs_scale=True))
        if "apd" in spreads:
            for other in (m for m in spreads if m != "apd"):
                a, b = spreads["apd"], spreads[other]
                out.append(self.test(
                    f"9 APD is more robust to the order than {other.upper()}",
                    f"order spread(apd) − order spread({other}) < 0", "final", [*a, *b],
                    _spread_difference(len(a), self.span), 0.0, "<", needs_scale=True))
        return out

    def section7(self) -> list[Verdict]:
        """§7: EWC, GEM and A-GEM perform poorly; memory and expansion methods do well,
        regularisation and gradient ones suffer (the paper's methods, then the registry's)."""
        out = [self.normalised(f"10 {m.upper()} performs poorly in RL", m, "<", basis)
               for m in ("ewc", "gem", "agem") for basis in BASES]
        category = self.runs.categories
        registry_good = [m for m in category if category[m] in GOOD_CATEGORIES]
        registry_poor = [m for m in category if m != "clos" and category[m] in POOR_CATEGORIES]
        for label, good, poor in (("the paper's methods", PAPER_GOOD, PAPER_POOR),
                                  ("the registry's categories, CLOS left out", registry_good,
                                   registry_poor)):
            for basis in BASES:
                out.append(self._groups(f"11 memory/expansion beat regularisation/gradient "
                                        f"({label})", good, poor, basis))
        return out

    def _groups(self, claim: str, good: Sequence[str], poor: Sequence[str],
                basis: str) -> Verdict:
        """Mean normalised P of the `good` methods minus that of the `poor` ones (each method
        weighing the same)."""
        samples = [(m, self.runs.get(basis, m)) for m in (*good, *poor)]
        n = len(good)
        return self.test(claim, f"mean P({'/'.join(good)}) − mean P({'/'.join(poor)}) > 0, "
                         f"normalised", basis, samples,
                         lambda *m: (np.mean(m[:n], axis=0) - np.mean(m[n:], axis=0))
                         / self.span, 0.0, ">", needs_scale=True)


def _spread_difference(n: int, span: float) -> Callable[..., np.ndarray]:
    """The order spread of the first n per-order means minus that of the rest, normalised."""
    def statistic(*means: np.ndarray) -> np.ndarray:
        return (np.ptp(np.stack(means[:n]), axis=0) - np.ptp(np.stack(means[n:]), axis=0)) / span
    return statistic
