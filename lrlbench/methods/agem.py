"""A-GEM (Chaudhry et al. 2019): keep the actor's step from increasing the average past loss.

Each update draws a reference batch from the episodic memories of the past tasks, ⌈B/t⌉
transitions from each of the t past tasks, and takes the gradient g_ref of the average of their
SAC actor losses, each past task through its own head and frozen critic. If the current
gradient g has g·g_ref < 0 it is replaced by its projection onto {x : x·g_ref ≥ 0},

    g̃ = g − (g·g_ref / ‖g_ref‖²) g_ref,

over the full actor parameter vector (trunk and every head, as in the multi-head variants of
A-GEM and GEM): g lives on the trunk and the current head, g_ref on the trunk and the past
heads, so the dot product is the trunk's, and a projection also gives the past heads a
gradient (−(g·g_ref/‖g_ref‖²) times theirs, which lowers the past losses).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lrlbench.methods.common import (
    BOOL,
    MEMORY_CAP,
    POSITIVE_INT,
    REFERENCE,
    EpisodicMemoryMethod,
    check_options,
    flat,
    optional,
)
from lrlbench.methods.registry import register
from lrlbench.sac.hooks import TaskContext


@dataclass(frozen=True)
class AGEMConfig:
    """Options of A-GEM."""

    memory_per_task: int = 10_000
    """Transitions kept per past task (a uniform subset of its replay buffer); Continual World's
    episodic_mem_per_task."""
    ref_batch_size: int = 128
    """Transitions per reference gradient, split evenly over the past tasks; Continual World's
    episodic_batch_size (A-GEM's own image experiments used 256)."""
    memory_cap_mb: float | None = None
    """Cap in MiB on all episodic memories together; None: no cap. Memories shrink evenly to
    stay under it."""
    reference: str = "memory"
    """"memory": the episodic memories (A-GEM); "buffer": fresh rows of the full past replay
    buffers every update (the paper authors' code)."""
    rows_per_task: int | None = None
    """Reference rows from each past task; None: ⌈ref_batch_size / t⌉ (the authors' code: 256
    from each)."""
    reference_entropy: bool = True
    """Whether the reference loss includes α log π; the authors' code uses − min Q alone."""
    trunk_only: bool = False
    """Project the trunk's gradient only (the authors' code); False: the full actor vector."""

    def __post_init__(self) -> None:
        check_options(self, memory_per_task=POSITIVE_INT, ref_batch_size=POSITIVE_INT,
                      memory_cap_mb=MEMORY_CAP, reference=REFERENCE,
                      rows_per_task=optional(POSITIVE_INT), reference_entropy=BOOL,
                      trunk_only=BOOL)


@register("agem", config=AGEMConfig, category="gradient")
class AGEM(EpisodicMemoryMethod):
    """Averaged gradient episodic memory: no actor step may raise the average past-task loss."""

    config: AGEMConfig

    def __init__(self, config: AGEMConfig) -> None:
        super().__init__(config)
        # Which actor parameters carry g and g_ref depends only on (task, past tasks): cached.
        self._layout_key: tuple[int, tuple[int, ...]] | None = None
        self._shared: list[int] = []
        self._ref_only: list[int] = []

    def reference_gradient(self, params: list[Tensor], ctx: TaskContext
                           ) -> tuple[Tensor | None, ...]:
        """∇ of the mean past-task actor loss on a fresh memory batch (None: unused parameter).

        Every past task's rows go through one batched pass (``past_actor_loss``: one trunk
        pass, one matmul per head and critic layer for all of them); an equal number of rows
        per task makes its mean over rows the mean of the tasks' losses. Draws the batch and
        the policy noise from the agent's generator.
        """
        cfg, agent, past = self.config, ctx.agent, self.past_tasks(ctx)
        per_task = cfg.rows_per_task or -(-cfg.ref_batch_size // len(past))
        if cfg.reference == "buffer":
            obs = torch.stack([agent.buffers[k].sample(per_task, agent.generator).obs
                               for k in past])
        else:
            obs = self.memory.stacked(past).sample(per_task, agent.generator)
        loss = agent.past_actor_loss(past, obs, entropy=cfg.reference_entropy)
        if cfg.trunk_only:
            trunk_ids = {id(p) for p in agent.actor.trunk.parameters()}
            grads = iter(torch.autograd.grad(loss, [p for p in params if id(p) in trunk_ids]))
            return tuple(next(grads) if id(p) in trunk_ids else None for p in params)
        return torch.autograd.grad(loss, params, allow_unused=True)

    def transform_grads(self, params: list[Tensor], ctx: TaskContext) -> None:
        past = self.past_tasks(ctx)
        if not past:
            return
        ref = self.reference_gradient(params, ctx)
        key = (ctx.task, tuple(past))
        if key != self._layout_key:
            self._layout_key = key
            self._shared = [i for i, r in enumerate(ref)
                            if r is not None and params[i].grad is not None]
            self._ref_only = [i for i, r in enumerate(ref)
                              if r is not None and params[i].grad is None]
        grads = [params[i].grad for i in self._shared]
        shared_ref = [ref[i] for i in self._shared]
        ref_only = [ref[i] for i in self._ref_only]
        dot = torch.dot(flat(grads), flat(shared_ref))
        norm2 = torch.stack(torch._foreach_norm(shared_ref + ref_only)).square().sum()
        dot_value, norm2_value = torch.stack([dot, norm2]).tolist()  # the one host sync
        if dot_value >= 0.0:
            return
        scale = -dot_value / norm2_value  # > 0: g̃ = g + scale · g_ref
        torch._foreach_add_(grads, shared_ref, alpha=scale)
        if ref_only:
            for i, grad in zip(self._ref_only, torch._foreach_mul(ref_only, scale), strict=True):
                params[i].grad = grad

    def keeps_memory(self) -> bool:
        return self.config.reference == "memory"

    def memory_changed(self) -> None:
        self._layout_key = None
