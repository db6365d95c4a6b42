"""The quadratic penalty of the regularisation methods: (λ/2)·q(θ_trunk), q one merged quadratic.

L2, EWC and MAS keep per-task state (anchors, Fishers, importances) and say how it merges into
one quadratic Σ_i w_i (θ_i − m_i)² + const; this module evaluates it with a handful of fused
kernels, caches it until the state changes, and checks the memory cap before the first task.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from lrlbench.methods.common.trunk import trunk_linears
from lrlbench.methods.common.validate import MIB
from lrlbench.sac.hooks import Method, TaskContext
from lrlbench.sac.networks import Actor
from lrlbench.sac.replay import Batch


class _WeightedSquaredDistance(torch.autograd.Function):
    """Σ_i ‖r_i ⊙ (θ_i − m_i)‖² over lists of tensors, with its gradient 2 r_i² ⊙ (θ_i − m_i).

    A handful of fused foreach kernels for the whole trunk, forward and backward, instead of
    autograd recording several ops per tensor. ``roots`` is a list like ``params`` or one float.
    """

    @staticmethod
    def forward(ctx: Any, centres: list[Tensor], roots: list[Tensor] | float, *params: Tensor
                ) -> Tensor:
        scaled = torch._foreach_sub(params, centres)
        torch._foreach_mul_(scaled, roots)
        ctx.roots = roots
        ctx.save_for_backward(*scaled)
        return torch.stack(torch._foreach_norm(scaled)).square().sum()

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        grads = torch._foreach_mul(ctx.saved_tensors, ctx.roots)
        torch._foreach_mul_(grads, 2.0 * grad)
        return (None, None, *grads)


@dataclass
class Quadratic:
    """Σ_i w_i (θ_i − m_i)² + const, stored as centres m, roots √w (tensors or one float)."""

    centres: list[Tensor]
    roots: list[Tensor] | float
    const: float

    def __call__(self, params: list[Tensor]) -> Tensor:
        return _WeightedSquaredDistance.apply(self.centres, self.roots, *params) + self.const


class QuadraticPenalty(Method, ABC):
    """A method whose loss term is (λ/2)·q(θ_trunk) for a quadratic q rebuilt after each task.

    Subclasses keep per-task state and say how it merges (``_merge``) and what it costs in
    bytes. This class caches the trunk's parameters and the merged quadratic (rebuilt lazily,
    on the parameters' device, after a task ends, a checkpoint is loaded or the actor changes),
    and checks the memory cap when a task begins, so a run that cannot fit fails at once
    rather than when a late task would overflow it.
    """

    term_name = "penalty"
    """Name under which the term is logged."""

    def __init__(self, config: Any) -> None:
        super().__init__(config)
        self._actor: Actor | None = None
        self._params: list[Tensor] = []
        self._quadratic: Quadratic | None = None

    @abstractmethod
    def _merge(self, device: torch.device) -> Quadratic | None:
        """The merged quadratic of the stored state, or None before any task ended."""

    @abstractmethod
    def _planned_bytes(self, trunk_bytes: int, num_tasks: int) -> int:
        """Bytes kept (stored state and merged cache) once ``num_tasks`` tasks have ended,
        for a trunk whose parameters take ``trunk_bytes``."""

    def penalised_bytes(self, actor: Actor) -> int:
        """Bytes of the parameters the penalty anchors: the whole trunk unless a variant
        penalises less (the authors' first-layer forms)."""
        return nbytes(list(actor.trunk.parameters()))

    # ----------------------------------------------------------------- hooks
    def before_task(self, ctx: TaskContext) -> None:
        cap = self.config.memory_cap_mb
        if cap is None:
            return
        num_tasks = ctx.agent.num_tasks
        needed = self._planned_bytes(self.penalised_bytes(ctx.agent.actor), num_tasks)
        if needed > cap * MIB:
            raise ValueError(
                f"{self.name}: memory_cap_mb={cap} is too small for what {num_tasks} tasks need "
                f"({needed / MIB:.3f} MiB)"
            )

    def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
        if self._actor is not actor:
            self._actor, self._params = actor, list(actor.trunk.parameters())
            self._quadratic = None
        if self._quadratic is None:
            self._quadratic = self._merge(self._params[0].device)
            if self._quadratic is None:
                return {}
        return {self.term_name: 0.5 * self.config.reg_coef * self._quadratic(self._params)}

    def _changed(self) -> None:
        """Drop the merged quadratic after the stored state changed."""
        self._quadratic = None


def trunk_snapshot(actor: Actor) -> list[Tensor]:
    """Detached copies of the trunk's parameters: an anchor θ*."""
    return [p.detach().clone() for p in actor.trunk.parameters()]


def first_layer_weight(actor: Actor) -> Tensor:
    """The weight of the trunk's input layer: what the paper authors' L2 and EWC penalise
    (``shared_linear1``'s weight in yangfanthu/ll_orthog, ewc.py lines 143-147)."""
    return trunk_linears(actor)[0].weight


def nbytes(tensors: list[Tensor]) -> int:
    """Bytes held by ``tensors``: what ``memory_bytes`` reports."""
    return sum(t.numel() * t.element_size() for t in tensors)
