"""The paper's claims (Yang et al. 2021, §6.3 and §7) as tests on an experiment's runs.

Each claim becomes one or more statistics of the complete runs, each with a 95 % interval,
and a verdict by a rule fixed before any reference grid existed (docs/results.md):

* **supported** where the interval lies wholly on the claimed side of the claim's bound (0 for
  "X beats Y"), **contradicted** where it lies wholly on the other side, and **not resolvable
  at this scale** where it contains the bound, or a method has one run (no spread) or none;
* every statistic is linear in the methods' mean per-run values (a difference of two
  methods' P, a level against 900, a normalised P against its bound), so its interval is
  Welch–Satterthwaite's t interval (`metrics.welch_interval`): with three seeds a side a
  percentile bootstrap covers a zero difference only ~80 % of the time;
* "does well" / "poor": *normalised* P, (P − P_random) / (P_oracle − P_random), above / below
  `GOOD` = 0.6. In the paper's own Table 1 the methods it calls good (ER 0.67, APD 0.87,
  CLOS 0.93) lie above it and those it calls poor (GEM 0.54, EWC 0.22, A-GEM 0.21) below, so
  the bound reads the paper's words, not its numbers. Tested as the linear statistic
  P − (1 − GOOD)·P_random − GOOD·P_oracle > 0 (its sign is the claim's; random's and
  oracle's runs enter with their own spread), shown on the normalised scale;
* "robust to the task order": an equivalence test — every pair of orders' P differ by less
  than `ROBUST` = 0.1 of the random-to-oracle range: two one-sided tests at 5 %, i.e. each
  pair's 90 % Welch interval inside the margin (an intersection-union test, so requiring
  every pair keeps the level at 5 %); contradicted where a pair's 95 % interval lies wholly
  outside it; "APD is the most robust" holds where APD passes it and the other fails it;
* "less stable": a larger *variation* — per already-trained task, the total variation of its
  return over the evaluations from the end of its training on, minus its net change (so a
  steady decline, forgetting, is not counted as instability), per evaluation step, averaged
  over tasks — and a larger P_best − P_final gap (what saving several policies and picking
  the best buys).

P claims are tested on P_final and on P_best (each run's best evaluation point, post hoc, as the
authors chose checkpoints), each normalised by random's and oracle's P on the same basis.
Claims other than the order claim use one order (the experiment's first, or `order_id`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import combinations

import numpy as np
import pandas as pd

from lrlbench import metrics
from lrlbench.report.frames import MULTITASK, REFERENCE_RUN, THRESHOLD, ReportError, Results
from lrlbench.report.render import number

GOOD = 0.6  # normalised P that counts as "does well" (see the module docstring)
ROBUST = 0.1  # equivalence margin between orders' P, a fraction of the random-to-oracle range
TOST_CONFIDENCE = 0.90  # two one-sided tests at 5 % each: the 90 % interval inside the margin
SUPPORTED, CONTRADICTED, UNRESOLVED = "supported", "contradicted", "not resolvable"
UNTESTABLE, CONTRAST = "not testable here", "contrast (no claim)"
PAPER_METHODS = ("sac", "l2", "ewc", "agem", "gem", "er", "clos", "apd")  # its lifelong rows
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
                f"{self.order_id} (claim 10: every order)")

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
    """Per-run values of the selection (NaN where undefined), by statistic and method; P_final
    by method and order; each method's category; K."""

    values: dict[str, dict[str, np.ndarray]]
    by_order: dict[str, dict[str, np.ndarray]]
    categories: dict[str, str]
    k: int

    def get(self, statistic: str, method: str) -> np.ndarray:
        return self.values[statistic].get(method, np.zeros(0))


def claims_table(results: Results, order_id: str | None = None, *,
                 threshold: float = THRESHOLD) -> ClaimsTable:
    """Every claim's verdicts on the complete runs of `order_id` (default: the experiment's
    first order); a ReportError when that order has no complete run."""
    lifelong = results.jobs.method != REFERENCE_RUN
    orders = list(dict.fromkeys(results.jobs.order_id[lifelong]))
    if not orders:
        raise ReportError(f"experiment {results.experiment!r} has no lifelong runs to test "
                          f"the paper's claims on")
    order_id = order_id or orders[0]
    if order_id not in orders:
        raise ReportError(f"no jobs with order {order_id!r} in experiment "
                          f"{results.experiment!r}; orders: {', '.join(orders)}")
    every = results.select(None).complete()
    if order_id not in every.orders():
        raise ReportError(f"no complete run on order {order_id!r} in experiment "
                          f"{results.experiment!r} yet")
    one = every.select(None, order_id)
    notes = [n for n in (results.select(None, order_id).exclusion_note(partial=False),
                         one.provenance_note()) if n]
    tester = _Tester(_per_run(one), threshold)
    verdicts = [*tester.section6(), *tester.order_claims(_per_run(every).by_order),
                *tester.section7()]
    notes += [f"verdict: {SUPPORTED} / {CONTRADICTED} where the 95 % interval lies wholly on "
              f"the claimed / the other side of the bound, else {UNRESOLVED} (also where a "
              f"method has one run or none)",
              "intervals: Welch–Satterthwaite t (each method's runs, or each order's, on their "
              "own)",
              f"normalised P = (P − P_random) / (P_oracle − P_random) on the same basis; 'does "
              f"well' > {GOOD:g}; 'robust to the order': every pair of orders' P within ± "
              f"{ROBUST:g} of the random-to-oracle range (an equivalence test)",
              "variation: per already-trained task, total variation of its return minus its "
              "net change, per evaluation step, averaged over tasks; P best: each run's best "
              "evaluation point, chosen post hoc"]
    return ClaimsTable(results.experiment, order_id, verdicts, notes)


def _per_run(results: Results) -> _Runs:
    """The per-run statistics every claim is made of, for the complete runs of `results`."""
    finals = results.finals()
    last, _ = results.final_rows(finals)
    owner = results.jobs.method.to_numpy()
    lifelong = owner != MULTITASK
    k = finals.p.shape[-1]
    nan = np.full(len(owner), np.nan)
    diagonal = np.diagonal(finals.p, axis1=-2, axis2=-1)
    per_run = {
        "final": last.mean(axis=-1),
        "best": metrics.best_performance(results.evaluation_points(finals)),
        "diagonal": np.where(lifelong, diagonal.mean(axis=-1), np.nan),
        "last": last[:, -1],
        "earlier": last[:, :-1].mean(axis=-1) if k > 1 else nan,
        "earlier_max": last[:, :-1].max(axis=-1) if k > 1 else nan,
        "forgetting": np.where(lifelong, metrics.mean_forgetting(finals.p), np.nan),
        "variation": _variation(results, finals.job_ids, k),
    }
    per_run["gap"] = per_run["best"] - per_run["final"]
    values = {name: {m: v[owner == m] for m in results.methods()} for name, v in per_run.items()}
    orders = results.jobs.order_id.to_numpy()
    by_order = {m: {o: per_run["final"][(owner == m) & (orders == o)]
                    for o in dict.fromkeys(orders[owner == m])} for m in results.methods()}
    return _Runs(values, by_order, {m: results.category(m) for m in results.methods()}, k)


def _variation(results: Results, job_ids: np.ndarray, k: int) -> np.ndarray:
    """Per job: for each task j < K−1, its returns from its final evaluation after training j
    on (then every later periodic and final one, in training order): total variation minus
    |net change|, per step; the mean over those tasks. NaN where no task has two such points."""
    ev = results.evaluations
    later = (((ev.kind == "final") & (ev.i >= ev.j)) | ((ev.kind == "periodic") & (ev.i > ev.j)))
    ev = ev[later & (ev.j < k - 1)].sort_values(["job_id", "j", "i", "x"], kind="stable")
    step = ev.groupby(["job_id", "j"]).mean_return.diff()
    by_task = step.groupby([ev.job_id, ev.j])
    excess = (by_task.apply(lambda d: d.abs().sum() - abs(d.sum())) / by_task.count())
    return excess.groupby(level=0).mean().reindex(job_ids).to_numpy(float)


class _Tester:
    """Turns per-run values into verdicts."""

    def __init__(self, runs: _Runs, threshold: float) -> None:
        self.runs, self.threshold = runs, threshold

    # -- the statistics ---------------------------------------------------------------------

    def linear(self, claim: str, test: str, basis: str,
               terms: Sequence[tuple[str, str, float]], bound: float, side: str, *,
               normalised: bool = False) -> Verdict:
        """Σ weight · mean(statistic of method) over `terms` against `bound` (side '>' claims
        above, '<' below), Welch interval. normalised: the statistic is P − (1 − GOOD)·P_random
        − GOOD·P_oracle (bound 0), shown on the normalised scale."""
        samples, labels, problem = [], [], None
        for method, statistic, _ in terms:
            x = self.runs.get(statistic, method)
            finite = x[np.isfinite(x)]
            dropped = x.size - finite.size
            labels.append(f"{method} {finite.size}" + (f" (+{dropped} NaN)" if dropped else ""))
            samples.append(finite)
            if problem is None and not x.size:
                problem = f"no complete runs of {method}"
            elif problem is None and not finite.size:
                problem = (f"undefined with K = {self.runs.k}" if self.runs.k == 1
                           else f"{statistic} undefined for the runs of {method}")
        runs = ", ".join(dict.fromkeys(labels))
        shown_bound = GOOD if normalised else bound
        if problem:
            return Verdict(claim, test, basis, np.nan, np.nan, np.nan, shown_bound, runs,
                           f"{UNRESOLVED}: {problem}")
        point, low, high = metrics.welch_interval(samples, [w for _, _, w in terms])
        if normalised:
            span = float(samples[2].mean() - samples[1].mean())  # oracle − random
            if not span > 0:
                return Verdict(claim, test, basis, np.nan, np.nan, np.nan, GOOD, runs,
                               f"{UNRESOLVED}: oracle's P is not above random's")
            point, low, high = (GOOD + v / span for v in (point, low, high))
            bound = GOOD
        if single := [m for (m, _, _), x in zip(terms, samples, strict=True) if x.size < 2]:
            verdict = f"{UNRESOLVED}: one run of {', '.join(dict.fromkeys(single))}"
        else:
            verdict = _decide(low, high, bound, side)
        return Verdict(claim, test, basis, point, low, high, bound, runs, verdict)

    def difference(self, claim: str, a: str, b: str, side: str, statistic: str = "final",
                   label: str = "P") -> Verdict:
        """mean(a) − mean(b) of one per-run statistic, claimed above (side '>') or below 0."""
        return self.linear(claim, f"{label}({a}) − {label}({b}) {side} 0",
                           statistic if statistic in BASES else "",
                           [(a, statistic, 1.0), (b, statistic, -1.0)], 0.0, side)

    def level(self, claim: str, method: str, statistic: str, label: str, side: str
              ) -> Verdict:
        """mean(statistic of method) against the learned threshold."""
        return self.linear(claim, f"{label}({method}) {side} {self.threshold:g}", "",
                           [(method, statistic, 1.0)], self.threshold, side)

    def normalised(self, claim: str, method: str, side: str, basis: str) -> Verdict:
        """Normalised P of `method` against GOOD, random and oracle on the same basis."""
        return self.linear(claim, f"normalised P({method}) {side} {GOOD:g}", basis,
                           [(method, basis, 1.0), ("random", basis, GOOD - 1.0),
                            ("oracle", basis, -GOOD)], 0.0, side, normalised=True)

    # -- the claims -------------------------------------------------------------------------

    def section6(self) -> list[Verdict]:
        """§6.3 and Figs. 2–3, on one order: claims 1–9."""
        out = [self.level("1a SAC only keeps the last task", "sac", "last",
                          "last task's return", ">"),
               self.level("1b SAC only keeps the last task", "sac", "earlier_max",
                          "best earlier task's return", "<"),
               self.difference("1c earlier tasks stay slightly above random", "sac", "random",
                               ">", "earlier", "earlier tasks' return")]
        out += [self.difference("2a L2 does worse than SAC", "l2", "sac", "<", b) for b in BASES]
        out.append(self.difference("2b L2 impedes learning the current task", "l2", "sac", "<",
                                   "diagonal", "mean p[j, j]"))
        out += [self.difference("3a EWC does better than SAC", "ewc", "sac", ">", b)
                for b in BASES]
        out += [self.difference("3b EWC does better than L2", "ewc", "l2", ">", b)
                for b in BASES]
        forgot = self.difference("3c EWC forgets much more than in supervised learning",
                                 "ewc", "sac", ">", "forgetting", "forgetting")
        out.append(Verdict(**{**forgot.__dict__, "verdict": f"{UNTESTABLE}: no supervised "
                              f"counterpart (EWC's forgetting against SAC's shown)"}))
        out += [self.difference("4 GEM beats A-GEM", "gem", "agem", ">", b) for b in BASES]
        out += [self.normalised("5 ER does well", "er", ">", b) for b in BASES]
        for basis in BASES:
            out.append(self.difference("6a CLOS beats A-GEM (gradient-based)", "clos", "agem",
                                       ">", basis))
            out.append(self.difference("6b CLOS beats GEM (gradient-based)", "clos", "gem",
                                       ">", basis))
            out.append(self._best_of_all("6c CLOS performs best of the paper's methods",
                                         basis))
        out += [self.level("7 ER, APD and CLOS keep earlier tasks high (Fig. 3)", m, "earlier",
                           "earlier tasks' return", ">") for m in ("er", "apd", "clos")]
        for other in ("er", "apd"):
            claim = f"8 CLOS is less stable than {other.upper()}"
            out.append(self.difference(claim, "clos", other, ">", "variation", "variation"))
            out.append(self.difference(claim, "clos", other, ">", "gap", "P best − P final"))
        out += [self.normalised("9 APD does well", "apd", ">", b) for b in BASES]
        return out

    def _best_of_all(self, claim: str, basis: str) -> Verdict:
        """CLOS against each other lifelong method of the paper's Table 1 that has runs, as an
        intersection-union test: supported only if CLOS beats every one, contradicted if one
        beats CLOS. The row shows the binding rival (the lowest lower bound)."""
        rivals = [m for m in PAPER_METHODS if m != "clos" and self.runs.get(basis, m).size]
        if not rivals:
            return self.difference(claim, "clos", "each other method", ">", basis)
        pairs = {m: self.difference(claim, "clos", m, ">", basis) for m in rivals}
        verdicts = [p.verdict for p in pairs.values()]
        if CONTRADICTED in verdicts:
            binding = next(m for m, p in pairs.items() if p.verdict == CONTRADICTED)
            verdict = CONTRADICTED
        else:
            binding = min(pairs, key=lambda m: pairs[m].low if np.isfinite(pairs[m].low)
                          else -math.inf)
            verdict = (SUPPORTED if all(v == SUPPORTED for v in verdicts)
                       else next(v for v in verdicts if v != SUPPORTED))
        shown = pairs[binding]
        test = f"P(clos) − P(each of {'/'.join(rivals)}) > 0; shown: {binding}"
        return Verdict(claim, test, basis, shown.estimate, shown.low, shown.high, 0.0,
                       shown.runs, verdict)

    def order_claims(self, by_order: dict[str, dict[str, np.ndarray]]) -> list[Verdict]:
        """Claim 10 (Fig. 4): the methods that do well (ER, CLOS, APD) are robust to the task
        order, SAC shown beside them as a contrast; APD the most robust."""
        out, robust = [], {}
        oracle, random = self.runs.get("final", "oracle"), self.runs.get("final", "random")
        span = float(oracle.mean() - random.mean()) if oracle.size and random.size else math.nan
        for method in ("er", "clos", "apd", "sac"):
            v = self._order_equivalence(method, by_order.get(method, {}), span)
            robust[method] = v.verdict
            out.append(v if method != "sac"
                       else Verdict(**{**v.__dict__, "verdict": f"{CONTRAST}: {v.verdict}"}))
        for other in ("er", "clos", "sac"):
            apd, theirs = robust["apd"], robust[other]
            if apd == SUPPORTED and theirs == CONTRADICTED:
                verdict = SUPPORTED
            elif apd == CONTRADICTED and theirs == SUPPORTED:
                verdict = CONTRADICTED
            else:
                verdict = UNRESOLVED
            out.append(Verdict(f"10 APD is more robust to the order than {other.upper()}",
                               f"APD robust (above) and {other.upper()} not", "final", np.nan,
                               np.nan, np.nan, ROBUST, "", verdict))
        return out

    def _order_equivalence(self, method: str, per_order: dict[str, np.ndarray], span: float
                           ) -> Verdict:
        """An equivalence test over orders: every pair of orders' P differ by less than
        ROBUST × the random-to-oracle range (each pair's 90 % Welch interval inside ±margin,
        two one-sided tests at 5 %: supported; one pair's 95 % interval wholly outside:
        contradicted). The row shows the pair of largest difference and its 95 % interval,
        on the normalised scale."""
        per_order = {o: x[np.isfinite(x)] for o, x in per_order.items()}
        runs = ", ".join(f"{method}/{o} {len(x)}" for o, x in per_order.items())
        claim = (f"10 {method.upper()} is robust to the task order" if method != "sac"
                 else "10 SAC's order effect, beside them")
        test = (f"|P(order a) − P(order b)| / range < {ROBUST:g}, every pair (supported: "
                f"each 90 % interval inside, TOST)")
        problem = None
        if len(per_order) < 2:
            problem = "fewer than two orders"
        elif thin := [o for o, x in per_order.items() if len(x) < 2]:
            problem = f"one run or none on order {', '.join(thin)}"
        elif not span > 0:
            problem = "no complete runs of random and of oracle above it"
        if problem:
            return Verdict(claim, test, "final", np.nan, np.nan, np.nan, ROBUST, runs,
                           f"{UNRESOLVED}: {problem}")
        margin = ROBUST * span
        pairs = {(a, b): metrics.welch_interval((per_order[a], per_order[b]), (1.0, -1.0))
                 for a, b in combinations(per_order, 2)}
        tost = [metrics.welch_interval((per_order[a], per_order[b]), (1.0, -1.0),
                                       confidence=TOST_CONFIDENCE)[1:] for a, b in pairs]
        if all(-margin < lo and hi < margin for lo, hi in tost):
            verdict = SUPPORTED
        elif any(lo > margin or hi < -margin for _, lo, hi in pairs.values()):
            verdict = CONTRADICTED
        else:
            verdict = UNRESOLVED
        (a, b), (d, lo, hi) = max(pairs.items(), key=lambda kv: abs(kv[1][0]))
        return Verdict(claim, f"{test}; shown: {a} − {b}, its 95 % interval", "final",
                       d / span, lo / span, hi / span, ROBUST, runs, verdict)

    def section7(self) -> list[Verdict]:
        """§7: EWC, GEM and A-GEM perform poorly; memory and expansion methods do well,
        regularisation and gradient ones suffer (the paper's methods, then the registry's);
        lifelong RL is more sensitive than supervised lifelong learning (not testable)."""
        out = [self.normalised(f"11 {m.upper()} performs poorly in RL", m, "<", basis)
               for m in ("ewc", "gem", "agem") for basis in BASES]
        category = self.runs.categories
        registry_good = [m for m in category if category[m] in GOOD_CATEGORIES]
        registry_poor = [m for m in category if m != "clos" and category[m] in POOR_CATEGORIES]
        for label, good, poor in (("the paper's methods", PAPER_GOOD, PAPER_POOR),
                                  ("the registry's categories, CLOS in neither", registry_good,
                                   registry_poor)):
            for basis in BASES:
                out.append(self._groups(f"12 memory/expansion beat regularisation/gradient "
                                        f"({label})", good, poor, basis))
        out.append(Verdict("13 lifelong RL is more sensitive than supervised lifelong "
                           "learning", "—", "", np.nan, np.nan, np.nan, np.nan, "",
                           f"{UNTESTABLE}: no supervised counterpart"))
        return out

    def _groups(self, claim: str, good: Sequence[str], poor: Sequence[str],
                basis: str) -> Verdict:
        """Mean P of the `good` methods minus that of the `poor` ones, each method weighing
        the same (its runs' mean)."""
        test = f"mean P({'/'.join(good)}) − mean P({'/'.join(poor)}) > 0"
        if not good or not poor:
            return Verdict(claim, test, basis, np.nan, np.nan, np.nan, 0.0, "",
                           f"{UNRESOLVED}: no complete runs of one of the groups")
        terms = [(m, basis, 1 / len(good)) for m in good]
        terms += [(m, basis, -1 / len(poor)) for m in poor]
        return self.linear(claim, test, basis, terms, 0.0, ">")


def _decide(low: float, high: float, bound: float, side: str) -> str:
    if np.isnan(low):
        return UNRESOLVED
    if (low > bound) if side == ">" else (high < bound):
        return SUPPORTED
    if (high < bound) if side == ">" else (low > bound):
        return CONTRADICTED
    return UNRESOLVED
