"""Plain SAC fine-tuned across tasks: the shared trunk is trained on each task in turn with no
protection, so it shows how much unprotected transfer forgets."""

from __future__ import annotations

from dataclasses import dataclass

from lrlbench.methods.registry import register
from lrlbench.sac.hooks import Method


@dataclass(frozen=True)
class FineTuneConfig:
    """SAC fine-tuning has no options beyond the SAC engine's own."""


@register("sac", config=FineTuneConfig, category="baseline")
class FineTune(Method):
    """SAC fine-tuned on each task in turn, with no protection against forgetting."""
