"""Reference runs: single-task SAC from scratch on each task of the protocol.

What Continual World calls reference runs: one job per (task, seed), with the same periodic
evaluations as every other job. They answer "does SAC learn this task at this budget?" and are
the reference of Continual World's forward transfer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from lrlbench.methods.registry import register
from lrlbench.sac.hooks import Method


@dataclass(frozen=True)
class ReferenceConfig:
    """Reference runs have no options beyond the SAC engine's own."""


@register("reference", config=ReferenceConfig, category="baseline")
class Reference(Method):
    """Single-task SAC from scratch, one job per task (Continual World's reference runs)."""

    layout: ClassVar[str] = "single-task"
