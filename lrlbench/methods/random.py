"""The lower reference: uniform random actions, never trained, only evaluated."""

from __future__ import annotations

from dataclasses import dataclass

from lrlbench.methods.registry import register
from lrlbench.sac.hooks import Method


@dataclass(frozen=True)
class RandomConfig:
    """The random agent has no options."""


@register("random", config=RandomConfig, category="baseline")
class RandomAgent(Method):
    """Uniform random actions on every task (evaluated only)."""

    trains = False
