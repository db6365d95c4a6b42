"""MAS: Memory Aware Synapses (Aljundi et al., ECCV 2018) on the shared trunk.

A parameter matters to a task as much as the policy's output is sensitive to it: for the
finished task t, over N observations x_s of its replay buffer,

    Ω_t,i = (1/N) Σ_s |∂‖f_t(x_s)‖² / ∂θ_i|,   f_t(x) = (μ_t(x), log σ_t(x)),

f_t being the whole output of task t's head (the Gaussian's mean before tanh and its clamped
log-std: the 2·|A| values the network outputs). Importances accumulate over tasks,
Ω ← Ω + Ω_t, and the loss adds (λ/2) Σ_i Ω_i (θ_i − θ*_i)² with θ* the trunk when the latest
task ended (the paper's accumulated Ω and previous-task anchor).

The per-sample absolute gradients are exact without a per-sample backward: for a Linear layer
z = Wx, ∂L_s/∂W = δ_s x_sᵀ, so Σ_s |∂L_s/∂W| = |δ|ᵀ|x| (|ab| = |a||b|), one matmul per layer
after one backward of Σ_s L_s (rows do not interact).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from lrlbench.methods.common import (
    MEMORY_CAP,
    NON_NEGATIVE,
    POSITIVE_INT,
    Quadratic,
    QuadraticPenalty,
    check_options,
    check_taps,
    nbytes,
    tap_linears,
    trunk_linears,
    trunk_snapshot,
)
from lrlbench.methods.registry import register
from lrlbench.sac.hooks import TaskContext
from lrlbench.sac.networks import Actor

IMPORTANCE_CHUNK = 256
"""Observations per backward when estimating the importance (bounds the taps' memory)."""


def mas_importance(actor: Actor, task: int, obs: Tensor) -> list[Tensor]:
    """Ω of ``task`` on the trunk parameters: mean over ``obs`` of |∂‖f(x)‖²/∂θ|, in
    ``actor.trunk.parameters()`` order (f = task's head output, mean and log-std)."""
    params = list(actor.trunk.parameters())
    linears = trunk_linears(actor)
    index = {id(p): i for i, p in enumerate(params)}
    importance = [torch.zeros_like(p) for p in params]
    with torch.enable_grad():
        for rows in obs.split(IMPORTANCE_CHUNK):
            with tap_linears(linears) as taps:
                mean, log_std = actor.head(actor.features(rows, task), task)
            check_taps(taps, linears)
            norm2 = mean.square().sum() + log_std.square().sum()
            deltas = torch.autograd.grad(norm2, [z for _, _, z in taps])
            for (layer, x, _), delta in zip(taps, deltas, strict=True):
                d = delta.abs().to(x.dtype)
                importance[index[id(layer.weight)]] += d.T @ x.detach().abs()
                if layer.bias is not None:
                    importance[index[id(layer.bias)]] += d.sum(0)
    return [i / len(obs) for i in importance]


@dataclass(frozen=True)
class MASConfig:
    """Options of MAS."""

    reg_coef: float = 2e4
    """λ in (λ/2) Σ Ω (θ − θ*)². Not tuned for this benchmark: EWC's Continual World strength
    (Continual World's MAS uses the same cl_reg_coef grid as EWC)."""
    importance_samples: int = 2560
    """Observations drawn (with replacement) from the finished task's buffer to estimate Ω
    (as EWC's Fisher)."""
    memory_cap_mb: float | None = None
    """Cap in MiB on Ω, the anchor and their merged form; None: no cap. A run whose state
    would not fit fails when its first task begins."""

    def __post_init__(self) -> None:
        check_options(self, reg_coef=NON_NEGATIVE, importance_samples=POSITIVE_INT,
                      memory_cap_mb=MEMORY_CAP)


@register("mas", config=MASConfig, category="regularisation")
class MAS(QuadraticPenalty):
    """Output-sensitivity-weighted quadratic pull of the trunk towards its last anchor."""

    term_name = "mas"
    config: MASConfig

    def __init__(self, config: MASConfig) -> None:
        super().__init__(config)
        self.tasks: list[int] = []
        self.anchor: list[Tensor] = []
        """θ* at the end of the latest task."""
        self.importance: list[Tensor] = []
        """Ω summed over the finished tasks."""

    def after_task(self, ctx: TaskContext) -> None:
        agent = ctx.agent
        obs = agent.buffers[ctx.task].sample(self.config.importance_samples, agent.generator).obs
        obs = obs.to(next(agent.actor.trunk.parameters()).dtype)
        omega = mas_importance(agent.actor, ctx.task, obs)
        self.importance = torch._foreach_add(self.importance, omega) if self.importance else omega
        self.anchor = trunk_snapshot(agent.actor)
        self.tasks.append(ctx.task)
        self._changed()

    def _merge(self, device: torch.device) -> Quadratic | None:
        if not self.anchor:
            return None
        return Quadratic([a.to(device) for a in self.anchor],
                         [w.to(device).sqrt() for w in self.importance], 0.0)

    def _planned_bytes(self, trunk_bytes: int, num_tasks: int) -> int:
        return 3 * trunk_bytes  # Ω, the anchor and √Ω

    def memory_bytes(self) -> dict[int, int]:
        # One running state, attributed to the task that produced it last.
        kept = {t: 0 for t in self.tasks}
        if self.tasks:
            kept[self.tasks[-1]] = nbytes(self.anchor) + nbytes(self.importance)
        return kept

    def state_dict(self) -> dict[str, Any]:
        return {"tasks": list(self.tasks), "anchor": list(self.anchor),
                "importance": list(self.importance)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.tasks = list(state["tasks"])
        self.anchor = list(state["anchor"])
        self.importance = list(state["importance"])
        self._changed()
