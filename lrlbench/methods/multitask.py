"""Multi-task SAC: the upper bound of what one shared network can hold, not a lifelong method.

One job trains on all K tasks of its order at once — whole episodes taken in turn from each
task, K × steps_per_task steps in all (each task gets its share), one head, critic and buffer
per task on the shared trunk — and is evaluated like the others; its p matrix has one row.
This is the multi-task reference every continual-RL benchmark reports (Continual World, COOM).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from lrlbench.methods.registry import register
from lrlbench.sac.hooks import Method


@dataclass(frozen=True)
class MultiTaskConfig:
    """Multi-task SAC has no options beyond the SAC engine's own."""


@register("multitask", config=MultiTaskConfig, category="baseline")
class MultiTask(Method):
    """Multi-task SAC on all tasks at once (an upper bound; its p matrix has one row)."""

    layout: ClassVar[str] = "joint"
