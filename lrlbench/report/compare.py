"""Measured P beside another result set: the paper's Table 1, or a second database.

`--against paper`: the paper's published mean and std of P per method (`paper_table1.toml`,
transcribed from Yang, Yang, Liu, Sun, CoRL 2021) beside the measured P_final, and Spearman's
ρ between the two orderings of the methods both have, with how many there are.

`--against DB_URL[:EXPERIMENT]`: a rerun against a reference result set of the same protocol
(equal config hashes; else a ReportError naming the fields that differ): per method, this
set's P minus the other's, with a Welch t interval (`metrics.welch_interval`: a percentile
bootstrap is too narrow at three runs a side), flagged where the interval excludes 0.
"""

from __future__ import annotations

import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np
import pandas as pd

from lrlbench import metrics
from lrlbench.report.frames import ReportError, Results
from lrlbench.report.render import number

PAPER = "paper"


@dataclass(frozen=True)
class Comparison:
    """Rows to display (cells), the numbers (frame) and the notes under them."""

    title: str
    headers: tuple[str, ...]
    cells: list[list[str]]
    frame: pd.DataFrame
    notes: list[str]


def paper_table() -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """The shipped Table 1: its source and, per lrlbench method, the paper's mean and std."""
    data = tomllib.loads(resources.files("lrlbench.report").joinpath("paper_table1.toml")
                         .read_text(encoding="utf-8"))
    return data["source"], data["methods"]


def against_paper(results: Results, methods: Sequence[str] | None = None,
                  order_id: str | None = None) -> Comparison:
    """The measured P_final (mean, std, runs) of each method beside the paper's."""
    measured = results.select(methods, order_id).run_performance()
    source, paper = paper_table()
    rows = []
    for method in [*measured, *(m for m in paper if m not in measured)]:
        runs = measured.get(method, np.zeros(0))
        summary = metrics.summarise(runs) if runs.size else None
        published = paper.get(method, {})
        rows.append({"method": method, "paper_mean": published.get("mean", np.nan),
                     "paper_std": published.get("std", np.nan),
                     "P_final": summary.mean if summary else np.nan,
                     "P_std": summary.std if summary else np.nan,
                     "runs": summary.n if summary else 0})
    frame = pd.DataFrame(rows)
    both = frame.dropna(subset=["paper_mean", "P_final"])
    rho = metrics.spearman(both.paper_mean.to_numpy(), both.P_final.to_numpy())
    cells = [[r.method, number(r.paper_mean), number(r.paper_std), number(r.P_final),
              number(r.P_std), str(r.runs)] for r in frame.itertuples()]
    notes = [f"Spearman's ρ between the paper's and the measured ordering of P: "
             f"{number(rho, 3)} over {len(both)} method(s) in both",
             f"paper: {source['authors']}, \"{source['title']}\", {source['venue']}, "
             f"{source['table'].split(':')[0]} (mean and std as published)"]
    absent = [m for m in frame.method[frame.runs == 0]]
    if absent:
        notes.append(f"not measured in experiment {results.experiment!r}: {', '.join(absent)}")
    return Comparison(f"experiment {results.experiment} against the paper's Table 1: P",
                      ("method", "paper mean", "paper std", "P final", "P std", "runs"),
                      cells, frame, notes)


def split_against(value: str) -> tuple[str, str | None]:
    """DB_URL[:EXPERIMENT] → (url, experiment or None). A tail after the last ':' that holds
    no '/' and is not a port number names the experiment ('sqlite:///runs.sqlite:exp')."""
    head, sep, tail = value.rpartition(":")
    if sep and head and "/" not in tail and not tail.isdigit() and not head.endswith(":/") \
            and head not in ("sqlite", "postgresql", "postgres"):
        return head, tail
    return value, None


def protocol_differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted paths of the fields where two stored protocols differ."""
    out = []
    for key in sorted(a.keys() | b.keys()):
        path = f"{prefix}{key}"
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            out += protocol_differences(x, y, f"{path}.")
        elif x != y or (key in a) != (key in b):
            out.append(path)
    return out


def against_results(mine: Results, other: Results, methods: Sequence[str] | None = None,
                    order_id: str | None = None, *,
                    confidence: float = metrics.CONFIDENCE) -> Comparison:
    """ΔP per method present in both (mine − other) with its Welch interval; a ReportError
    when the two experiments were run under different protocols."""
    if mine.protocol_hash != other.protocol_hash:
        fields = protocol_differences(mine.protocol, other.protocol) or ["(the hash only)"]
        raise ReportError(f"experiments {mine.experiment!r} and {other.experiment!r} have "
                          f"different protocols (config hash {mine.protocol_hash[:8]} vs "
                          f"{other.protocol_hash[:8]}); fields that differ: {', '.join(fields)}")
    a = mine.select(methods, order_id).run_performance()
    b = other.select(order_id=order_id).run_performance()
    rows = []
    for method in [m for m in a if m in b]:
        diff, low, high = metrics.welch_interval((a[method], b[method]), (1.0, -1.0),
                                                 confidence=confidence)
        rows.append({"method": method, "P_this": a[method].mean(), "runs_this": a[method].size,
                     "P_other": b[method].mean(), "runs_other": b[method].size, "diff": diff,
                     "low": low, "high": high, "differs": bool(low > 0 or high < 0)})
    if not rows:
        raise ReportError(f"no method has complete runs in both {mine.experiment!r} and "
                          f"{other.experiment!r}")
    frame = pd.DataFrame(rows)
    cells = [[r.method, f"{number(r.P_this)} ({r.runs_this})",
              f"{number(r.P_other)} ({r.runs_other})", number(r.diff),
              f"[{number(r.low)}, {number(r.high)}]", "yes" if r.differs else ""]
             for r in frame.itertuples()]
    only = sorted(set(a) ^ set(b))
    notes = [f"ΔP = this P − other P; {confidence:.0%} Welch interval; 'differs': the "
             f"interval excludes 0; n/a: fewer than two runs on a side"]
    if only:
        notes.append(f"in one set only: {', '.join(only)}")
    return Comparison(f"experiment {mine.experiment} against {other.experiment} (same protocol "
                      f"{mine.protocol_hash[:8]}): P", ("method", "P this (runs)",
                                                        "P other (runs)", "ΔP",
                                                        f"{confidence:.0%} CI", "differs"),
                      cells, frame, notes)
