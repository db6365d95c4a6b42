"""GEM (Lopez-Paz & Ranzato 2017): no actor step may increase any single past task's loss.

Each update takes one gradient g_k per past task k from its episodic memory (its SAC actor loss
through its own head and frozen critic); G stacks them (t × P, the full actor parameter vector).
If some g·g_k < 0, GEM's dual QP is solved in float64 with quadprog,

    min_v ½ vᵀ(GGᵀ + εI)v + (Gg)ᵀv  subject to  v ≥ margin,

and g is replaced by g̃ = Gᵀv + g. A past task's gradient lives on the trunk and its own head
only, so GGᵀ = G_trunk G_trunkᵀ + diag(‖g_k,head‖²), Gg = G_trunk g_trunk, and g̃ changes the
trunk's gradient and gives past head k the gradient v_k g_k,head.

The t gradients come from one backward pass: the forward (one batched pass over every past
task's rows) records each trunk Linear's input x and output z; one backward of Σ_k L_k gives
∂L_k/∂z on task k's rows (tasks share no rows and no head) and each head's gradient; task k's
weight gradient is then δ_kᵀ x_k, one batched matmul per layer for all tasks. (A loop of t
backward passes does the same work with t times the overhead; ``is_grads_batched`` over the
stacked losses does t times the work, since every cotangent runs through every task's graph.
At the paper's shapes, 5 tasks of 256 rows, one thread: this 51 ms, the loop 80 ms,
``is_grads_batched`` 240 ms, before the forward was batched too.)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import quadprog
import torch
from torch import Tensor, nn
from torch.nn.utils.rnn import pad_sequence

from lrlbench.methods.common import (
    BOOL,
    MEMORY_CAP,
    NON_NEGATIVE,
    POSITIVE_INT,
    REFERENCE,
    EpisodicMemoryMethod,
    check_options,
    check_taps,
    flat,
    optional,
    tap_linears,
    trunk_linears,
)
from lrlbench.methods.registry import register
from lrlbench.sac.hooks import TaskContext
from lrlbench.sac.networks import Actor
from lrlbench.sac.replay import Batch


@dataclass(frozen=True)
class GEMConfig:
    """Options of GEM."""

    memory_per_task: int = 256
    """Transitions kept per past task (a uniform subset of its replay buffer); GEM's
    n_memories."""
    memory_batch_size: int | None = None
    """Transitions per past-task gradient, drawn with replacement from its memory; None: the
    whole memory every update, as GEM does."""
    memory_strength: float = 0.5
    """The QP's margin (v ≥ margin); GEM's memory_strength."""
    qp_eps: float = 1e-3
    """ε in GGᵀ + εI, keeping the QP strictly convex; GEM's value."""
    memory_cap_mb: float | None = None
    """Cap in MiB on all episodic memories together; None: no cap. Memories shrink evenly to
    stay under it."""
    reference: str = "memory"
    """"memory": each past task's episodic memory (GEM); "buffer": fresh rows of its full
    replay buffer every update, memory_batch_size (or memory_per_task) of them (the paper
    authors' code: 256)."""
    reference_entropy: bool = True
    """Whether the past-task loss includes α log π; the authors' code uses − min Q alone."""
    trunk_only: bool = False
    """Project the trunk's gradient only, leaving the past heads without a gradient (the
    authors' code); False: the full actor vector, as GEM's formula."""

    def __post_init__(self) -> None:
        check_options(self, memory_per_task=POSITIVE_INT,
                      memory_batch_size=optional(POSITIVE_INT), memory_strength=NON_NEGATIVE,
                      qp_eps=NON_NEGATIVE, memory_cap_mb=MEMORY_CAP, reference=REFERENCE,
                      reference_entropy=BOOL, trunk_only=BOOL)


class PastGradients(NamedTuple):
    """Per past task (rows, in ``tasks`` order): its gradient on the flattened trunk, and on
    its own head (every other head's is zero)."""

    tasks: list[int]
    trunk: Tensor
    """(t, trunk parameters), in ``actor.trunk.parameters()`` order."""
    heads: list[list[Tensor]]
    """Task k's gradients of ``actor.heads[k].parameters()``."""


class _TrunkLayout(NamedTuple):
    params: list[Tensor]
    linears: list[nn.Linear]
    position: dict[int, int]  # id(layer) -> index in linears
    index: dict[int, int]  # id(parameter) -> index in params


def solve_dual(gram: Tensor, gg: Tensor, margin: float, eps: float) -> Tensor:
    """GEM's v = argmin ½ vᵀ(GGᵀ + εI)v + (Gg)ᵀv s.t. v ≥ margin, given GGᵀ and Gg (float64)."""
    t = len(gram)
    p = 0.5 * (gram + gram.T) + eps * torch.eye(t, dtype=gram.dtype, device=gram.device)
    v = quadprog.solve_qp(p.cpu().numpy(), -gg.cpu().numpy(), np.eye(t),
                          np.full(t, float(margin)))[0]
    return torch.from_numpy(v).to(gram.device)


def per_task_rows(tensors: list[Tensor], rows: list[int], dtype: torch.dtype) -> Tensor:
    """(t, longest, features): one batched pass's (Σ rows, features) tensor cut into the t
    tasks' equal blocks, or one tensor per task zero-padded (zero rows add nothing)."""
    if len(tensors) == 1:
        return tensors[0].to(dtype).view(len(rows), rows[0], -1)
    return pad_sequence([t.to(dtype) for t in tensors], batch_first=True)


@register("gem", config=GEMConfig, category="gradient")
class GEM(EpisodicMemoryMethod):
    """Gradient episodic memory: no actor step may raise any single past task's loss."""

    config: GEMConfig

    def __init__(self, config: GEMConfig) -> None:
        super().__init__(config)
        self._layout: _TrunkLayout | None = None

    def _trunk_layout(self, actor: Actor) -> _TrunkLayout:
        if self._layout is None:
            linears = trunk_linears(actor)
            params = list(actor.trunk.parameters())
            self._layout = _TrunkLayout(
                params, linears, {id(m): i for i, m in enumerate(linears)},
                {id(p): i for i, p in enumerate(params)},
            )
        return self._layout

    def keeps_memory(self) -> bool:
        return self.config.reference == "memory"

    def before_task(self, ctx: TaskContext) -> None:
        if ctx.agent.config.single_head:
            raise ValueError("gem does not support sac.single_head=true: its dual keeps each "
                             "past task's head gradient separate, which a shared head is not")

    def _batch(self, task: int, ctx: TaskContext) -> Batch:
        size, generator = self.config.memory_batch_size, ctx.agent.generator
        if self.config.reference == "buffer":
            return ctx.agent.buffers[task].sample(size or self.config.memory_per_task,
                                                  generator)
        if size is not None:
            return self.memory.sample(task, size, generator)
        return self.memory.whole(task)

    def past_gradients(self, ctx: TaskContext) -> PastGradients:
        """g_k of every past task k, from one backward pass (see the module docstring).

        When the past tasks' batches have equal sizes (always, unless a task's buffer held
        fewer transitions than memory_per_task) their forward is one batched pass too
        (``past_actor_loss``: Σ_k L_k is K times its mean over all rows); otherwise one pass
        per task. Batches (when sampled) and policy noise come from the agent's generator.
        """
        agent = ctx.agent
        layout = self._trunk_layout(agent.actor)
        past = self.past_tasks(ctx)
        batches = [self._batch(k, ctx) for k in past]
        rows = [len(b.obs) for b in batches]
        entropy = self.config.reference_entropy
        passes: list[list[tuple[nn.Linear, Tensor, Tensor]]] = []
        if len(set(rows)) == 1:
            with tap_linears(layout.linears) as taps:
                loss = len(past) * agent.past_actor_loss(
                    past, torch.stack([b.obs for b in batches]), entropy=entropy)
            passes.append(taps)
        else:
            losses = []
            for k, batch in zip(past, batches, strict=True):
                with tap_linears(layout.linears) as taps:
                    losses.append(agent.actor_loss(k, batch, entropy=entropy))
                passes.append(taps)
            loss = torch.stack(losses).sum()
        for taps in passes:
            check_taps(taps, layout.linears)
            taps.sort(key=lambda tap: layout.position[id(tap[0])])
        heads = [list(agent.actor.heads[k].parameters()) for k in past]
        outputs = [z for taps in passes for _, _, z in taps]
        grads = torch.autograd.grad(loss, outputs + [p for head in heads for p in head])
        n_layers, dtype = len(layout.linears), layout.params[0].dtype
        per_param: list[Tensor | None] = [None] * len(layout.params)
        for j, layer in enumerate(layout.linears):
            # (In the parameters' dtype: under bf16 autocast the taps are bf16.)
            x = per_task_rows([taps[j][1].detach() for taps in passes], rows, dtype)
            d = per_task_rows(list(grads[j:len(outputs):n_layers]), rows, dtype)
            per_param[layout.index[id(layer.weight)]] = torch.bmm(d.transpose(1, 2), x)
            if layer.bias is not None:
                per_param[layout.index[id(layer.bias)]] = d.sum(1)
        trunk = torch.cat([g.reshape(len(past), -1) for g in per_param], dim=1)
        head_grads = iter(grads[len(outputs):])
        return PastGradients(past, trunk, [[next(head_grads) for _ in h] for h in heads])

    def transform_grads(self, params: list[Tensor], ctx: TaskContext) -> None:
        if not self.past_tasks(ctx):
            return
        past = self.past_gradients(ctx)
        layout = self._trunk_layout(ctx.agent.actor)
        grads = [p.grad for p in layout.params]
        g_trunk = flat(grads)
        if not bool((past.trunk @ g_trunk < 0).any()):  # the one host sync
            return
        # Only now (a violation) in float64: GGᵀ = G_trunk G_trunkᵀ + diag(‖g_k,head‖²).
        trunk64 = past.trunk.double()
        gram = trunk64 @ trunk64.T
        if not self.config.trunk_only:
            gram += torch.diag(torch.stack([flat(h).double().square().sum() for h in past.heads]))
        v = solve_dual(gram, trunk64 @ g_trunk.double(), self.config.memory_strength,
                       self.config.qp_eps)
        step = (v @ trunk64).to(g_trunk.dtype)
        sizes = [g.numel() for g in grads]
        torch._foreach_add_([g.view(-1) for g in grads], list(step.split(sizes)))
        if self.config.trunk_only:
            return
        heads = ctx.agent.actor.heads
        for k, coef, head_grads in zip(past.tasks, v.tolist(), past.heads, strict=True):
            for p, grad in zip(heads[k].parameters(), head_grads, strict=True):
                p.grad = coef * grad
