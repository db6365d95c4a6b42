"""APD: Additive Parameter Decomposition (Yoon et al., ICLR 2020) of the actor's trunk.

Each bias-free trunk layer's weight for task t is reconstructed as

    θ_t = σ ⊙ M_t + τ̃_{g(t)} + τ_t,     M_t = sigmoid(v_t) ∈ (0, 1)^out, one per output unit,

with σ shared, a learnable per-task mask M_t (broadcast along each row, the paper's
column-wise ⊗ in its In × Out layout), a sparse task-adaptive τ_t and, once a task has been
consolidated, its cluster's shared τ̃_g (zero before). Training task t updates σ, v_t, τ_t
(and head t); the loss adds

    λ1 Σ_l ‖τ_t‖₁ + λ2 Σ_{i<t} ‖θ*_i − (σ ⊙ M_i + τ̃_{g(i)} + τ_i)‖²

where θ*_i is task i's reconstructed weight when it ended. Past tasks' masks and τ are frozen,
so the drift term is Σ_i Σ_o M_i[o]² ‖σ_o − σ^(i)_o‖² (σ^(i): σ when task i ended), a sum of
row-weighted quadratics in σ that is merged into one: a_o ‖σ_o − c_o‖² + R with a = Σ_i M_i²,
c the a-weighted mean of the σ^(i) and R the constant. The method keeps one σ-sized centre,
not a dense θ*_i per task, and the term costs the same however many tasks are past.

When a task ends its τ entries with |τ| ≤ ``prune_threshold`` are set to zero. Every
``consolidate_every`` tasks (the paper's hierarchical knowledge consolidation, Sec. 3.2) the
finished tasks' full adaptive parameters τ̃_{g(i)} + τ_i are re-clustered per layer by k-means
(k = ``clusters_per_consolidation`` × rounds so far); in each cluster of two or more, the
entries whose spread max − min over the members is ≤ β move to the cluster's τ̃_g (the
midpoint) and leave the members' τ_i, so each reconstructed weight moves by at most β/2;
θ*_i moves with it (consolidation is not drift), so the merged drift term is unchanged.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lrlbench.methods.common import (
    MEMORY_CAP,
    MIB,
    NON_NEGATIVE,
    POSITIVE_INT,
    check_options,
)
from lrlbench.methods.registry import register
from lrlbench.sac.hooks import Method, TaskContext
from lrlbench.sac.networks import Actor, ActorSpec, build_trunk
from lrlbench.sac.replay import Batch

if TYPE_CHECKING:
    from collections.abc import Iterator

SPARSE_ENTRY_BYTES = 8
"""A kept τ entry stored sparsely: its fp32 value and an int32 flat index."""


class DecomposedTrunk(nn.Module):
    """σ, per-task mask logits v_t and τ_t of every layer, and the consolidated τ̃ per task.

    ``shared_tau{l}[t]`` is τ̃_{g(t)} of layer l, duplicated for every member of the cluster
    (dense here; ``APD.memory_bytes`` counts one sparse copy per cluster) and ``cluster{l}[t]``
    its cluster id (−1 before task t is consolidated). Buffers of fixed shape, so the module's
    state dict has the same keys however many tasks have been consolidated.
    """

    def __init__(self, spec: ActorSpec) -> None:
        super().__init__()
        linears = [m for m in build_trunk(spec) if isinstance(m, nn.Linear)]
        self.shapes = [tuple(m.weight.shape) for m in linears]
        self.num_tasks = spec.num_tasks
        # σ is the engine's default trunk initialisation over sigmoid(0) = ½: every task's
        # θ_t = σ ⊙ ½ then starts as a default-initialised trunk.
        self.sigma = nn.ParameterList(nn.Parameter(2.0 * m.weight.detach()) for m in linears)
        self.mask_logits = nn.ParameterList(
            nn.Parameter(torch.zeros(out)) for _ in range(self.num_tasks) for out, _ in self.shapes
        )
        self.tau = nn.ParameterList(
            nn.Parameter(torch.zeros(shape)) for _ in range(self.num_tasks) for shape in self.shapes
        )
        for layer, shape in enumerate(self.shapes):
            self.register_buffer(f"shared_tau{layer}", torch.zeros(self.num_tasks, *shape))
            self.register_buffer(f"cluster{layer}", torch.full((self.num_tasks,), -1))
        self._consolidated: set[int] = set()
        self.register_load_state_dict_post_hook(lambda module, _keys: module.refresh())

    def refresh(self) -> None:
        """Re-read which tasks have a τ̃ from the cluster buffers (after a load or clustering)."""
        self._consolidated = {int(t) for t in torch.nonzero(self.cluster0 >= 0).flatten()}

    def masks(self, task: int) -> list[nn.Parameter]:
        return list(self.mask_logits[task * len(self.shapes) : (task + 1) * len(self.shapes)])

    def taus(self, task: int) -> list[nn.Parameter]:
        return list(self.tau[task * len(self.shapes) : (task + 1) * len(self.shapes)])

    def shared(self, layer: int) -> Tensor:
        return getattr(self, f"shared_tau{layer}")

    def clusters(self, layer: int) -> Tensor:
        return getattr(self, f"cluster{layer}")

    def weights(self, task: int) -> list[Tensor]:
        """θ_task of every layer: σ ⊙ sigmoid(v_task) + τ̃_{g(task)} + τ_task."""
        out = []
        for layer, (s, v, t) in enumerate(zip(self.sigma, self.masks(task), self.taus(task),
                                              strict=True)):
            if task in self._consolidated:
                t = t + self.shared(layer)[task]
            out.append(torch.addcmul(t, s, torch.sigmoid(v).unsqueeze(1)))
        return out

    def forward(self, obs: Tensor, task: int) -> Tensor:
        x = obs
        for w in self.weights(task):
            x = F.relu(F.linear(x, w))
        return x


class DecomposedActor(Actor):
    """The engine's actor with an APD trunk: task t's features use θ_t."""

    trunk: DecomposedTrunk

    def __init__(self, spec: ActorSpec) -> None:
        super().__init__(spec, trunk=DecomposedTrunk(spec))

    def features(self, obs: Tensor, task: int) -> Tensor:
        return self.trunk(obs, task)


def kmeans(vectors: Tensor, k: int, iterations: int, generator: torch.Generator) -> Tensor:
    """Cluster ids (n,) of Lloyd's k-means started from k distinct random rows.

    As the authors' code: a fixed number of iterations; an empty cluster keeps its centroid.
    """
    n = vectors.shape[0]
    start = torch.randperm(n, generator=generator, device=generator.device)[:k]
    centroids = vectors[start.to(vectors.device)]
    for _ in range(iterations):
        assign = torch.cdist(vectors, centroids).argmin(dim=1)
        counts = torch.bincount(assign, minlength=k).unsqueeze(1)
        sums = torch.zeros_like(centroids).index_add_(0, assign, vectors)
        centroids = torch.where(counts > 0, sums / counts.clamp(min=1), centroids)
    return torch.cdist(vectors, centroids).argmin(dim=1)


@dataclass(frozen=True)
class APDConfig:
    """Options of APD. Defaults are the authors' CIFAR-100 Split run (cifar100_apd_bash.py in
    their code), the paper's main setting."""

    l1_coef: float = 4e-4
    """λ1 on ‖τ_t‖₁ (the authors' l1_hyp)."""
    drift_coef: float = 100.0
    """λ2 on Σ_{i<t} ‖θ*_i − θ_i‖² (the authors' approx_hyp)."""
    prune_threshold: float = 4e-4
    """τ entries with |τ| ≤ this are zeroed when their task ends (the authors prune at l1_hyp)."""
    consolidate_every: int = 5
    """s: tasks between hierarchical consolidations (the authors' clustering_iter)."""
    clusters_per_consolidation: int = 2
    """k-means clusters per consolidation round so far: k = this × tasks / s (k_centroides)."""
    consolidation_gap: float = 1e-2
    """β: entries whose max − min over a cluster is ≤ β are shared (the authors' e_gap_hyp)."""
    kmeans_iterations: int = 100
    """Lloyd iterations of each k-means (the authors run 100)."""
    memory_cap_mb: float | None = None
    """Cap in MiB on what is kept for past tasks (masks, sparse τ and τ̃, the drift centre);
    None: no cap. A finished task's τ is pruned harder (its largest entries kept) to fit; a run
    whose masks and drift centre alone would not fit fails when its first task begins."""

    def __post_init__(self) -> None:
        check_options(self, l1_coef=NON_NEGATIVE, drift_coef=NON_NEGATIVE,
                      prune_threshold=NON_NEGATIVE, consolidation_gap=NON_NEGATIVE,
                      consolidate_every=POSITIVE_INT, clusters_per_consolidation=POSITIVE_INT,
                      kmeans_iterations=POSITIVE_INT, memory_cap_mb=MEMORY_CAP)


@register("apd", config=APDConfig, category="expansion")
class APD(Method):
    """Shared σ, per-task masks and sparse task-adaptive τ, with hierarchical consolidation."""

    config: APDConfig

    def __init__(self, config: APDConfig) -> None:
        super().__init__(config)
        self.actor: DecomposedActor | None = None
        self.tasks: list[int] = []
        # Merged drift quadratic per layer: Σ_o a_o ‖σ_o − c_o‖², plus the constant residual.
        self.anchor_weight: list[Tensor] = []
        self.anchor: list[Tensor] = []
        self.anchor_residual = 0.0
        self._roots: list[Tensor] | None = None

    def build_actor(self, spec: ActorSpec) -> Actor:
        self.actor = DecomposedActor(spec)
        return self.actor

    def _trunk(self) -> DecomposedTrunk:
        if self.actor is None:
            raise RuntimeError("apd acts through its own actor; build the agent with it")
        return self.actor.trunk

    # ----------------------------------------------------------------- hooks
    def before_task(self, ctx: TaskContext) -> None:
        cap = self.config.memory_cap_mb
        if cap is None or self.tasks:
            return
        trunk = self._trunk()
        needed = trunk.num_tasks * self._mask_bytes() + self._anchor_bytes()
        if needed > cap * MIB:
            raise ValueError(
                f"apd: memory_cap_mb={cap} cannot hold the masks and drift centre of "
                f"{trunk.num_tasks} tasks ({needed / MIB:.3f} MiB)"
            )

    def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
        trunk = self._trunk()
        l1 = torch.stack(torch._foreach_norm(trunk.taus(ctx.task), 1)).sum()
        terms = {"apd_l1": self.config.l1_coef * l1}
        if self.anchor:
            if self._roots is None:
                self._roots = [(a.sqrt().unsqueeze(1) * torch.ones_like(c)).contiguous()
                               for a, c in zip(self.anchor_weight, self.anchor, strict=True)]
            scaled = torch._foreach_mul(torch._foreach_sub(list(trunk.sigma), self.anchor),
                                        self._roots)
            drift = torch.stack(torch._foreach_norm(scaled)).square().sum()
            terms["apd_drift"] = self.config.drift_coef * (drift + self.anchor_residual)
        return terms

    @torch.no_grad()
    def after_task(self, ctx: TaskContext) -> None:
        trunk = self._trunk()
        task = ctx.task
        self._prune(task)
        self._add_anchor(task)
        if task not in self.tasks:
            self.tasks.append(task)
        if len(self.tasks) % self.config.consolidate_every == 0:
            rounds = len(self.tasks) // self.config.consolidate_every
            k = min(len(self.tasks), self.config.clusters_per_consolidation * rounds)
            self.consolidate(self.tasks, k, ctx.agent.generator)
        trunk.refresh()
        self._enforce_cap(task)

    # ----------------------------------------------------------------- task end
    def _prune(self, task: int) -> None:
        for tau in self._trunk().taus(task):
            tau.mul_(tau.abs() > self.config.prune_threshold)

    def _add_anchor(self, task: int) -> None:
        """Fold task's ‖(σ − σ^(task)) ⊙ M_task‖² into the merged quadratic (float64 update)."""
        trunk = self._trunk()
        if not self.anchor:
            self.anchor_weight = [torch.zeros(out, device=s.device) for s, (out, _) in
                                  zip(trunk.sigma, trunk.shapes, strict=True)]
            self.anchor = [torch.zeros_like(s) for s in trunk.sigma]
        residual = 0.0
        for layer, (s, v) in enumerate(zip(trunk.sigma, trunk.masks(task), strict=True)):
            w = torch.sigmoid(v.double()).square()
            a = self.anchor_weight[layer].double()
            c = self.anchor[layer].double()
            total = a + w
            diff = s.double() - c
            residual += float((a * w / total * diff.square().sum(dim=1)).sum())
            self.anchor[layer] = (c + (w / total).unsqueeze(1) * diff).float()
            self.anchor_weight[layer] = total.float()
        self.anchor_residual += residual
        self._roots = None

    def consolidate(self, tasks: list[int], k: int, generator: torch.Generator) -> None:
        """Re-cluster the tasks' full τ per layer and move near-equal entries to τ̃_g."""
        trunk = self._trunk()
        beta = self.config.consolidation_gap
        for layer in range(len(trunk.shapes)):
            shared, clusters = trunk.shared(layer), trunk.clusters(layer)
            taus = [trunk.taus(t)[layer] for t in tasks]
            full = torch.stack([shared[t] + tau for t, tau in zip(tasks, taus, strict=True)])
            # On the CPU: CUDA's index_add_ sums in no fixed order, and the clusters decide
            # which weights every later task shares (the same numbers as before on the CPU).
            assign = kmeans(full.flatten(1).cpu(), k, self.config.kmeans_iterations, generator)
            for group in assign.unique().tolist():
                members = torch.nonzero(assign == group).flatten().tolist()
                block = full[members]
                if len(members) == 1:
                    keep, tilde = torch.ones_like(block[0], dtype=torch.bool), 0.0
                else:
                    high, low = block.amax(dim=0), block.amin(dim=0)
                    keep = (high - low) > beta
                    tilde = torch.where(keep, 0.0, 0.5 * (high + low))
                for row, j in enumerate(members):
                    taus[j].copy_(block[row] * keep)
                    shared[tasks[j]] = tilde
            clusters[tasks] = assign.to(clusters.device, clusters.dtype)

    def _enforce_cap(self, task: int) -> None:
        """Prune ``task``'s τ to its largest entries if the cap would otherwise be exceeded."""
        cap = self.config.memory_cap_mb
        if cap is None:
            return
        over = sum(self.memory_bytes().values()) - int(cap * MIB)
        if over <= 0:
            return
        taus = self._trunk().taus(task)
        flat = torch.cat([t.detach().flatten() for t in taus])
        keep = int((flat != 0).sum()) - math.ceil(over / SPARSE_ENTRY_BYTES)
        if keep < 0:
            raise ValueError(
                f"apd: memory_cap_mb={cap} is exceeded by {over} bytes even with task {task}'s "
                "τ pruned to nothing"
            )
        kept = torch.zeros_like(flat, dtype=torch.bool)
        kept[flat.abs().topk(keep).indices] = True
        for t, mask in zip(taus, kept.split([t.numel() for t in taus]), strict=True):
            t.mul_(mask.view_as(t))

    # ----------------------------------------------------------------- accounting
    def _mask_bytes(self) -> int:
        return sum(out for out, _ in self._trunk().shapes) * 4

    def _anchor_bytes(self) -> int:
        shapes = self._trunk().shapes
        return sum(out * inp * 4 + out * 4 for out, inp in shapes) + 8

    def memory_bytes(self) -> dict[int, int]:
        """Per past task: its masks, its τ and its share of its clusters' τ̃ as sparse entries,
        and an even share of the merged drift centre (remainders to the earliest task)."""
        if not self.tasks:
            return {}
        trunk = self._trunk()
        out = {t: self._mask_bytes() for t in self.tasks}
        for t in self.tasks:
            out[t] += SPARSE_ENTRY_BYTES * sum(int((x != 0).sum()) for x in trunk.taus(t))
        for layer in range(len(trunk.shapes)):
            clusters = trunk.clusters(layer)
            for members in _groups(clusters, self.tasks):
                nbytes = SPARSE_ENTRY_BYTES * int((trunk.shared(layer)[members[0]] != 0).sum())
                for t, share in zip(members, _split(nbytes, len(members)), strict=True):
                    out[t] += share
        for t, share in zip(self.tasks, _split(self._anchor_bytes(), len(self.tasks)),
                            strict=True):
            out[t] += share
        return out

    # ----------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict[str, Any]:
        return {
            "tasks": list(self.tasks),
            "anchor_weight": list(self.anchor_weight),
            "anchor": list(self.anchor),
            "anchor_residual": self.anchor_residual,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.tasks = list(state["tasks"])
        self.anchor_weight = list(state["anchor_weight"])
        self.anchor = list(state["anchor"])
        self.anchor_residual = float(state["anchor_residual"])
        self._roots = None


def _groups(clusters: Tensor, tasks: list[int]) -> Iterator[list[int]]:
    """The tasks of each cluster (of two or more), from a layer's cluster ids."""
    ids = clusters.tolist()
    members = sorted((ids[t], t) for t in tasks if ids[t] >= 0)
    for _, group in itertools.groupby(members, key=lambda pair: pair[0]):
        tasks_in = [t for _, t in group]
        if len(tasks_in) > 1:
            yield tasks_in


def _split(total: int, parts: int) -> list[int]:
    """``total`` in ``parts`` integer shares summing to it, the remainder on the first."""
    share = total // parts
    return [share + total - share * parts] + [share] * (parts - 1)
