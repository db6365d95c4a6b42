"""EWC: a quadratic pull of the shared trunk weighted by each past task's diagonal Fisher.

Offline (Kirkpatrick et al. 2017): (λ/2) Σ_k Σ_i F_k,i (θ_i − θ*_k,i)², an anchor θ*_k and a
Fisher F_k per task. Online (Schwarz et al. 2018): one running Fisher F ← γF + F_k and the latest
anchor. F of the tanh-Gaussian policy, as in Continual World (Wołczyk et al. 2021); tanh is
invertible, so the Fisher is the Gaussian's: per sample s and action dimension a,

    F_i = E_s[ max(c, Σ_a (∂μ_a/∂θ_i)² / (σ_a² + ε) + 2 σ_a² (∂ log σ_a/∂θ_i)² / (σ_a² + ε)) ]

(with ε = 0, c = 0: E_s Σ_a (∂μ_a/∂θ_i)²/σ_a² + 2 (∂ log σ_a/∂θ_i)², the exact Fisher).

Per-sample squared gradients are computed exactly without a Jacobian per sample: for a Linear
layer z = Wx, ∂y/∂W_oi = (∂y/∂z_o) x_i, so Σ_a w_a (∂y_a/∂W_oi)² = (Σ_a w_a (∂y_a/∂z_o)²) x_i².
One forward records each layer's (x, z); one backward, batched over the 2·|A| outputs with
``is_grads_batched`` (cotangent √w_a e_a), gives every ∂y_a/∂z for every sample.

``penalty="authors"`` is the paper authors' first-order form instead (yangfanthu/ll_orthog,
ewc.py lines 118-144 and 151), with no Fisher: every update, for each past task k,
g_k = ∂L_k/∂W on ``batch_size`` fresh rows of k's full buffer, L_k = mean − min Q^k through
k's head and critic, W the first trunk layer's weight, and the term λ Σ_k Σ_i g_k,i (W_i − W*_k,i)
with g_k held constant (so its gradient is λ Σ_k g_k).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from lrlbench.methods.common import (
    BOOL,
    FRACTION,
    MEMORY_CAP,
    NON_NEGATIVE,
    POSITIVE_INT,
    Quadratic,
    QuadraticPenalty,
    check_options,
    check_taps,
    first_layer_weight,
    nbytes,
    one_of,
    tap_linears,
    trunk_linears,
    trunk_snapshot,
)
from lrlbench.methods.registry import register
from lrlbench.sac.hooks import TaskContext
from lrlbench.sac.networks import Actor
from lrlbench.sac.replay import Batch

FISHER_CHUNK = 64
"""Samples per backward when estimating the Fisher: bounds the (samples, out, in) per-sample
Fisher of the widest layer to ~34 MB at the paper's shapes."""


def diagonal_fisher(actor: Actor, task: int, obs: Tensor, variance_eps: float = 0.0,
                    fisher_min: float = 0.0) -> list[Tensor]:
    """Diagonal Fisher of ``task``'s policy on the trunk parameters, averaged over ``obs``.

    Each sample's Fisher (summed over action dimensions) is clipped below at ``fisher_min``
    before averaging; ``variance_eps`` is added to σ² in the denominators (Continual World's
    choices; both 0 give the exact Fisher). Returned in ``actor.trunk.parameters()`` order.
    """
    params = list(actor.trunk.parameters())
    linears = trunk_linears(actor)
    index = {id(p): i for i, p in enumerate(params)}
    fisher = [torch.zeros_like(p) for p in params]
    with torch.enable_grad():
        for rows in obs.split(FISHER_CHUNK):
            with tap_linears(linears) as taps:
                mean, log_std = actor.head(actor.features(rows, task), task)
            check_taps(taps, linears)
            var = (2.0 * log_std.detach()).exp()
            roots = torch.cat([(var + variance_eps).rsqrt(), (2.0 * var / (var + variance_eps))
                               .sqrt()], dim=-1)
            # Cotangent a (of 2|A|) is √w_a on output a of every row: one batched backward.
            cotangents = torch.diag_embed(roots).movedim(1, 0)
            deltas = torch.autograd.grad(
                torch.cat([mean, log_std], dim=-1), [z for _, _, z in taps], cotangents,
                is_grads_batched=True,
            )
            for (layer, x, _), delta in zip(taps, deltas, strict=True):
                d = delta.square().sum(0)  # (rows, out): Σ_a w_a (∂y_a/∂z_o)²
                per_sample = d[:, :, None] * x.detach().square()[:, None, :]
                fisher[index[id(layer.weight)]] += per_sample.clamp_min_(fisher_min).sum(0)
                if layer.bias is not None:
                    fisher[index[id(layer.bias)]] += d.clamp_min(fisher_min).sum(0)
    return [f / len(obs) for f in fisher]


@dataclass(frozen=True)
class EWCConfig:
    """Options of EWC."""

    reg_coef: float = 2e4
    """λ in (λ/2) Σ_k Σ F_k (θ − θ*_k)². Continual World (Wołczyk et al. 2021) uses
    cl_reg_coef = 1e4 on a penalty without the ½, so 2e4 here is its strength."""
    fisher_samples: int = 2560
    """Observations drawn (with replacement) from the finished task's replay buffer to
    estimate its Fisher; Continual World: 10 batches of 256."""
    fisher_min: float = 1e-5
    """Lower clip of each sample's Fisher before averaging; Continual World's value."""
    variance_eps: float = 1e-6
    """ε added to σ² in the Fisher's denominators; Continual World's value."""
    online: bool = False
    """Online EWC (Schwarz et al. 2018): one running Fisher and the latest anchor, instead of
    one of each per past task (Kirkpatrick et al. 2017)."""
    online_decay: float = 1.0
    """γ in the online update F ← γF + F_k; 1.0 is Continual World's (it sums the Fishers and
    keeps the latest anchor: online EWC with γ = 1)."""
    memory_cap_mb: float | None = None
    """Cap in MiB on the anchors, Fishers and their merged form; None: no cap. A run whose
    state would not fit fails when its first task begins."""
    penalty: str = "fisher"
    """"fisher": the above, whole trunk. "authors": the first-order form on the first layer
    (the module doc); ``reg_coef`` is then the authors' ``ewc_gamma`` (1e-2 there), no ½."""

    def __post_init__(self) -> None:
        check_options(self, reg_coef=NON_NEGATIVE, fisher_samples=POSITIVE_INT,
                      fisher_min=NON_NEGATIVE, variance_eps=NON_NEGATIVE, online=BOOL,
                      online_decay=FRACTION, memory_cap_mb=MEMORY_CAP,
                      penalty=one_of("fisher", "authors"))
        if self.penalty == "authors" and self.online:
            raise ValueError('EWCConfig.online = True is invalid with penalty = "authors"; '
                             "the authors keep one anchor per past task")


@register("ewc", config=EWCConfig, category="regularisation")
class EWC(QuadraticPenalty):
    """Fisher-weighted quadratic pull of the shared trunk towards its past-task parameters."""

    term_name = "ewc"
    config: EWCConfig

    def __init__(self, config: EWCConfig) -> None:
        super().__init__(config)
        self.tasks: list[int] = []
        """Past tasks, in the order they ended."""
        self.anchors: list[list[Tensor]] = []
        """Offline: θ*_k per past task; online: only the latest."""
        self.fishers: list[list[Tensor]] = []
        """Offline: F_k per past task; online: the running Fisher only."""

    def after_task(self, ctx: TaskContext) -> None:
        cfg, agent = self.config, ctx.agent
        if cfg.penalty == "authors":
            self.anchors.append([first_layer_weight(agent.actor).detach().clone()])
            self.tasks.append(ctx.task)
            return
        obs = agent.buffers[ctx.task].sample(cfg.fisher_samples, agent.generator).obs
        obs = obs.to(next(agent.actor.trunk.parameters()).dtype)
        fisher = diagonal_fisher(agent.actor, ctx.task, obs, cfg.variance_eps, cfg.fisher_min)
        anchor = trunk_snapshot(agent.actor)
        if cfg.online:
            if self.fishers:
                fisher = torch._foreach_add(torch._foreach_mul(self.fishers[0], cfg.online_decay),
                                            fisher)
            self.anchors, self.fishers = [anchor], [fisher]
        else:
            self.anchors.append(anchor)
            self.fishers.append(fisher)
        self.tasks.append(ctx.task)
        self._changed()

    def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
        if self.config.penalty != "authors":
            return super().loss_terms(actor, batch, ctx)
        if not self.anchors:
            return {}
        agent, weight = ctx.agent, first_layer_weight(actor)
        total = weight.new_zeros(())
        for task, (anchor,) in zip(self.tasks, self.anchors, strict=True):
            rows = agent.buffers[task].sample(agent.config.batch_size, agent.generator)
            (grad,) = torch.autograd.grad(agent.actor_loss(task, rows, entropy=False), weight)
            total = total + (grad * (weight - anchor)).sum()
        return {self.term_name: self.config.reg_coef * total}

    def penalised_bytes(self, actor: Actor) -> int:
        if self.config.penalty == "authors":
            return nbytes([first_layer_weight(actor)])
        return super().penalised_bytes(actor)

    def _merge(self, device: torch.device) -> Quadratic | None:
        if not self.anchors:
            return None
        # Σ_k F_k(θ − a_k)² = W(θ − m)² + Σ_k F_k(a_k − m)², W = Σ_k F_k, m = Σ_k F_k a_k / W,
        # in float64: with one anchor, m = a exactly (a float32 product is exact in float64)
        # and the penalty is exactly 0 there. Where W = 0 the centre is irrelevant (0).
        centres, roots, const = [], [], 0.0
        for anchors, fishers in zip(zip(*self.anchors, strict=True),
                                    zip(*self.fishers, strict=True), strict=True):
            a = torch.stack(anchors).to(device, torch.float64)
            f = torch.stack(fishers).to(device, torch.float64)
            w = f.sum(0)
            m = torch.where(w > 0, (f * a).sum(0) / w, 0.0)
            const += float((f * (a - m).square()).sum())
            centres.append(m.to(anchors[0].dtype))
            roots.append(w.sqrt().to(anchors[0].dtype))
        return Quadratic(centres, roots, const)

    def _planned_bytes(self, trunk_bytes: int, num_tasks: int) -> int:
        if self.config.penalty == "authors":
            return trunk_bytes * num_tasks  # one first-layer anchor per task
        # Anchors and Fishers (one pair online, one per task offline), plus centres and roots.
        return trunk_bytes * (4 if self.config.online else 2 * num_tasks + 2)

    def memory_bytes(self) -> dict[int, int]:
        if self.config.online:  # one running state, attributed to the task that produced it
            kept = {t: 0 for t in self.tasks}
            if self.tasks:
                kept[self.tasks[-1]] = nbytes(self.anchors[0]) + nbytes(self.fishers[0])
            return kept
        if self.config.penalty == "authors":
            return {t: nbytes(a) for t, a in zip(self.tasks, self.anchors, strict=True)}
        return {t: nbytes(a) + nbytes(f)
                for t, a, f in zip(self.tasks, self.anchors, self.fishers, strict=True)}

    def state_dict(self) -> dict[str, Any]:
        return {
            "tasks": list(self.tasks),
            "anchors": [list(a) for a in self.anchors],
            "fishers": [list(f) for f in self.fishers],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if self.config.online and len(state["anchors"]) > 1:
            raise ValueError("an offline EWC state (one anchor per task) cannot load into "
                             "online EWC")
        self.tasks = list(state["tasks"])
        self.anchors = [list(a) for a in state["anchors"]]
        self.fishers = [list(f) for f in state["fishers"]]
        self._changed()

