"""L2: pull the shared trunk towards its parameters at the end of every past task.

Penalty (λ/2) Σ_k ‖θ − θ*_k‖² over the trunk's parameters θ, one anchor θ*_k stored when task k
ends. A sum of isotropic quadratics is one quadratic, K‖θ − θ̄‖² + Σ_k ‖θ*_k − θ̄‖² with θ̄ the
anchors' mean, so an update costs the same O(|θ|) however many tasks are past. The same merged
form (with per-parameter weights) serves EWC; both build on ``common.QuadraticPenalty``.

``penalty="authors"`` is the paper authors' form instead (yangfanthu/ll_orthog, ewc.py lines
145-147 and 151): λ Σ_k Σ_i (W_i − W*_k,i), the plain signed sum of the differences (neither
squared nor absolute; its gradient is the constant λK), on the first trunk layer's weight W only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from lrlbench.methods.common import (
    MEMORY_CAP,
    NON_NEGATIVE,
    Quadratic,
    QuadraticPenalty,
    check_options,
    first_layer_weight,
    nbytes,
    one_of,
    trunk_snapshot,
)
from lrlbench.methods.registry import register
from lrlbench.sac.hooks import TaskContext
from lrlbench.sac.networks import Actor
from lrlbench.sac.replay import Batch


@dataclass(frozen=True)
class L2Config:
    """Options of the L2 penalty."""

    reg_coef: float = 2e5
    """λ in (λ/2) Σ_k ‖θ − θ*_k‖². Continual World (Wołczyk et al. 2021) uses cl_reg_coef = 1e5
    on a penalty without the ½, so 2e5 here is its strength. With ``penalty="authors"`` it is
    the authors' ``ewc_gamma`` (1e-2 there), with no ½."""
    memory_cap_mb: float | None = None
    """Cap in MiB on the anchors (and the merged mean); None: no cap. A run whose anchors
    would not fit fails when its first task begins."""
    penalty: str = "quadratic"
    """"quadratic": the above, whole trunk. "authors": λ Σ_k Σ (W − W*_k) on the first
    layer's weight W (the module doc)."""

    def __post_init__(self) -> None:
        check_options(self, reg_coef=NON_NEGATIVE, memory_cap_mb=MEMORY_CAP,
                      penalty=one_of("quadratic", "authors"))


@register("l2", config=L2Config, category="regularisation")
class L2(QuadraticPenalty):
    """Quadratic pull of the shared trunk towards its parameters after each past task."""

    term_name = "l2"
    config: L2Config

    def __init__(self, config: L2Config) -> None:
        super().__init__(config)
        self.tasks: list[int] = []
        self.anchors: list[list[Tensor]] = []
        """Per past task: the trunk's parameters ("authors": the first layer's weight)."""
        self._anchor_sum: float | None = None
        """"authors": Σ_k Σ_i W*_k,i in float64, cached until the anchors change."""

    def after_task(self, ctx: TaskContext) -> None:
        self.tasks.append(ctx.task)
        if self.config.penalty == "authors":
            self.anchors.append([first_layer_weight(ctx.agent.actor).detach().clone()])
        else:
            self.anchors.append(trunk_snapshot(ctx.agent.actor))
        self._anchor_sum = None
        self._changed()

    def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
        if self.config.penalty != "authors":
            return super().loss_terms(actor, batch, ctx)
        if not self.anchors:
            return {}
        if self._anchor_sum is None:
            self._anchor_sum = sum(float(a[0].double().sum()) for a in self.anchors)
        # Σ_k Σ_i (W_i − W*_k,i) = K Σ_i W_i − Σ_k Σ_i W*_k,i
        weight = first_layer_weight(actor)
        value = len(self.anchors) * weight.sum() - self._anchor_sum
        return {self.term_name: self.config.reg_coef * value}

    def penalised_bytes(self, actor: Actor) -> int:
        if self.config.penalty == "authors":
            return nbytes([first_layer_weight(actor)])
        return super().penalised_bytes(actor)

    def _merge(self, device: torch.device) -> Quadratic | None:
        if not self.anchors:
            return None
        # Σ_k ‖θ − a_k‖² = K‖θ − ā‖² + Σ_k ‖a_k − ā‖²; the mean and constant in float64, so
        # one anchor gives ā = a_1 exactly and a penalty of exactly 0 there.
        k = len(self.anchors)
        stacked = [torch.stack(a).to(device, torch.float64) for a in zip(*self.anchors,
                                                                         strict=True)]
        means = [s.mean(0) for s in stacked]
        const = sum(float((s - m).square().sum()) for s, m in zip(stacked, means, strict=True))
        dtype = self.anchors[0][0].dtype
        return Quadratic([m.to(dtype) for m in means], math.sqrt(k), const)

    def _planned_bytes(self, trunk_bytes: int, num_tasks: int) -> int:
        if self.config.penalty == "authors":
            return trunk_bytes * num_tasks  # an anchor per task, nothing merged
        return trunk_bytes * (num_tasks + 1)  # an anchor per task and their mean

    def memory_bytes(self) -> dict[int, int]:
        return {t: nbytes(a) for t, a in zip(self.tasks, self.anchors, strict=True)}

    def state_dict(self) -> dict[str, Any]:
        return {"tasks": list(self.tasks), "anchors": [list(a) for a in self.anchors]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.tasks = list(state["tasks"])
        self.anchors = [list(a) for a in state["anchors"]]
        self._anchor_sum = None
        self._changed()
