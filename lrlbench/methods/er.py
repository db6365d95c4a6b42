"""Experience replay with tiny episodic memories (Chaudhry et al. 2019), for the SAC actor.

When a task ends, a uniform subset of its buffer becomes its episodic memory. Every later actor
update adds the SAC actor loss on a batch replayed from those memories, each past task's rows
through that task's own head and its own frozen critic and temperature:

    L = L_t(B_t) + (1/K) Σ_k L_k(B_k),   L_k(B) = mean_{s∈B} α_k log π_k(a|s) − min_j Q^k_j(s, a)

with K past tasks and B_k ~ memory_k, a ~ π_k(·|s). The replay batch is split evenly over the
past tasks (stratified, ⌈B/K⌉ rows each, as A-GEM here), the expectation of the paper's uniform
draw from the union of equal-sized memories. All past tasks go through one trunk pass, one
batched head matmul and one batched pass of their stacked critics, whatever K is
(``SACAgent.past_actor_loss``); the replay itself is ``common.ReplayMethod``, which CLOS
shares. ``replay="authors"`` is the paper authors' scheme instead (``ReplayConfig.replay``):
one task per update from {0..t}, current included, full buffer, − min Q.
"""

from __future__ import annotations

from dataclasses import dataclass

from lrlbench.methods.common import ReplayConfig, ReplayMethod
from lrlbench.methods.registry import register


@dataclass(frozen=True)
class ERConfig(ReplayConfig):
    """Options of experience replay."""


@register("er", config=ERConfig, category="memory")
class ExperienceReplay(ReplayMethod):
    """Replay of past tasks' tiny episodic memories through their own heads and critics."""

    config: ERConfig
