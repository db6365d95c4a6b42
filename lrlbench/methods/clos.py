"""CLOS: ORTHOG-SUBSPACE (Chaudhry, Khan, Dokania, Torr, NeurIPS 2020) on the SAC actor.

Three parts, as in the paper:

1. A fixed projection per task on the trunk's output features φ(x): the tasks' bases U_t are
   disjoint column blocks (rank r = trunk_out // num_tasks) of one random orthogonal
   trunk_out × trunk_out matrix drawn from the agent's initialisation seed, so
   U_iᵀU_j = δ_ij I and P_t = U_t U_tᵀ are mutually orthogonal projections. Head t reads
   P_t φ(x). The gradient that task t's loss sends into φ therefore lies in span(U_t).
2. Every trunk weight matrix X (n × p, n ≥ p; a wide one is handled as its transpose) starts
   orthonormal, XᵀX = I, and stays on that Stiefel manifold: the engine's Adam step
   X → X + D is replaced by the Cayley retraction of its tangent part,
       Y = (I − W/2)⁻¹ (I + W/2) X,   W = A Xᵀ − X Aᵀ,   A = D − ½ X XᵀD
   (Li, Fuxin, Todorovic 2020, their Ŵ with the step D in place of the momentum). Every layer
   then maps its input isometrically (‖Xh‖ = ‖h‖); a square layer is also an isometry
   backwards, which is the paper's argument for gradients of different tasks staying
   orthogonal below the features (the widening layers, 21→256 and 256→512, can be isometric
   only forwards).
3. Experience replay of past tasks' tiny episodic memories, as ``er`` (``common.ReplayMethod``;
   the projections apply to the replayed rows through ``SubspaceActor.stacked_features``).

The Cayley transform is computed in closed form without any n × n matrix: with K = XᵀD,
T = D − XK and E = ¼(Kᵀ − K + TᵀT) (p × p), the Woodbury identity on W = [A X][X −A]ᵀ gives
    Y = X + T + (2X + T) F,   F = (I + E)⁻¹ − I,
four (n × p)·(p × p)-sized products per layer; for square X, T = 0 and Y = X(I + 2F).
(I + E)⁻¹ is summed as its Neumann series to E³: at Adam's step sizes ‖E‖ ≈ 5e-3, so the
neglected terms (~1e-9) are below fp32 resolution, and since E's first-order part ¼(Kᵀ − K) is
skew they would move XᵀX only at higher order still. Every ``REORTHONORMALISE_EVERY``
updates one Newton–Schulz step X ← X(3I − XᵀX)/2 removes the fp32 rounding that would
otherwise random-walk XᵀX away from I over 80k updates (~2e-6 after 8k updates without it).

``variant="authors"`` is the paper authors' code instead (yangfanthu/ll_orthog, sac.py lines
198-200 and 260-310, model.py lines 13-15 and 420): Xavier-uniform initialisation (not
orthonormal); during the first task plain Adam on every actor parameter; from the second task
on, Adam on the heads only and, per trunk weight W with gradient G, one Cayley SGD step
(``authors_cayley_step``) with step size min(lr, 1/‖A‖₁), ‖·‖₁ the entrywise sum of |A_ij|.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lrlbench.methods.common import ReplayConfig, ReplayMethod, check_options, one_of
from lrlbench.methods.registry import register
from lrlbench.sac.hooks import TaskContext
from lrlbench.sac.networks import Actor, ActorSpec

REORTHONORMALISE_EVERY = 100
"""Updates between Newton–Schulz clean-ups of the trunk's fp32 orthogonality drift."""
NEUMANN_TERMS = 3
"""Highest power of E kept in (I + E)⁻¹ = Σ (−E)^k (see the module doc for the error)."""


def random_orthogonal(n: int) -> Tensor:
    """A Haar-random n × n orthogonal matrix from the global torch RNG (QR with sign fix)."""
    q, r = torch.linalg.qr(torch.randn(n, n, dtype=torch.float64))
    return (q * torch.sign(torch.diagonal(r))).float()


class SubspaceActor(Actor):
    """Orthonormal bias-free trunk (``init="xavier"``: the authors' Xavier-uniform trunk and
    heads); head t reads the features projected onto span(U_t)."""

    def __init__(self, spec: ActorSpec, init: str = "orthogonal") -> None:
        super().__init__(spec)
        rank = spec.trunk_out // spec.num_tasks
        if rank == 0:
            raise ValueError(
                f"clos needs trunk_out >= num_tasks for a rank-1 subspace per task, "
                f"got trunk_out={spec.trunk_out}, num_tasks={spec.num_tasks}"
            )
        for layer in self.trunk:
            if isinstance(layer, nn.Linear):
                if init == "xavier":
                    nn.init.xavier_uniform_(layer.weight)
                else:
                    nn.init.orthogonal_(layer.weight)
        if init == "xavier":  # the authors' mean and log-std heads are two Linear(F, act)
            with torch.no_grad():
                for head in dict.fromkeys(self.heads):
                    for half in head.weight.chunk(2):
                        nn.init.xavier_uniform_(half)
        basis = random_orthogonal(spec.trunk_out)[:, : rank * spec.num_tasks]
        # bases[t] = U_t, columns t·r … (t+1)·r − 1 of the orthogonal matrix.
        self.register_buffer("bases", basis.view(spec.trunk_out, spec.num_tasks, rank)
                             .permute(1, 0, 2).contiguous())
        self._index: tuple[tuple[int, ...], Tensor] | None = None

    def features(self, obs: Tensor, task: int) -> Tensor:
        u = self.bases[task]
        return self.trunk(obs) @ u @ u.T

    def stacked_features(self, obs: Tensor, tasks: Sequence[int]) -> Tensor:
        """One trunk pass for all K blocks, then P_k on block k: one batched matmul pair."""
        k, m, _ = obs.shape
        u = self.bases.index_select(0, self._task_index(tuple(tasks)))
        features = self.trunk(obs.view(k * m, -1)).view(k, m, -1)
        return torch.bmm(torch.bmm(features, u), u.transpose(1, 2))

    def _task_index(self, tasks: tuple[int, ...]) -> Tensor:
        """``tasks`` as an index tensor on the bases' device, cached (a Python list index would
        be copied to the device, with a stream sync, on every call)."""
        if (self._index is None or self._index[0] != tasks
                or self._index[1].device != self.bases.device):
            self._index = (tasks, torch.tensor(tasks, device=self.bases.device))
        return self._index[1]

    def stiefel_weights(self) -> list[Tensor]:
        """The trunk's weights as tall (n ≥ p) views whose columns are kept orthonormal."""
        weights = [m.weight for m in self.trunk if isinstance(m, nn.Linear)]
        return [w if w.shape[0] >= w.shape[1] else w.T for w in weights]


def neumann_inverse_minus_identity(e: Tensor) -> Tensor:
    """(I + E)⁻¹ − I = Σ_{k=1..NEUMANN_TERMS} (−E)^k, by Horner's rule."""
    f = -e
    for _ in range(NEUMANN_TERMS - 1):
        f = -(e + e @ f)
    return f


def cayley_retraction(x: Tensor, d: Tensor) -> Tensor:
    """Cayley retraction of the step ``d`` at ``x`` (n × p, XᵀX = I): see the module doc."""
    k = x.T @ d
    if x.shape[0] == x.shape[1]:
        f = neumann_inverse_minus_identity(0.25 * (k.T - k))
        return torch.addmm(x, x, f, alpha=2.0)
    t = torch.addmm(d, x, k, alpha=-1.0)
    e = torch.addmm(k.T - k, t.T, t).mul_(0.25)
    f = neumann_inverse_minus_identity(e)
    return torch.addmm(x + t, torch.add(t, x, alpha=2.0), f)


def authors_cayley_step(w: Tensor, g: Tensor, lr: float) -> Tensor:
    """The authors' Cayley SGD step of W (out × in) along its gradient G (sac.py lines
    289-297): A = GWᵀ − WGᵀ, τ = min(lr, 1/(‖A‖₁ + 1e-8)), and two fixed-point iterations of
    Y = W − (τ/2) A (W + Y) from Y₀ = W − τAW. Preserves WᵀW (to second order in τ)."""
    a = g @ w.T - w @ g.T
    # min(lr, 1/(‖A‖₁ + 1e-8)) in float64 on A's device (no host sync), as Python computed it
    tau = (1.0 / (a.abs().sum().double() + 1e-8)).clamp(max=lr)
    y = w - tau * (a @ w)
    for _ in range(2):
        y = w - 0.5 * tau * (a @ (w + y))
    return y


def newton_schulz(x: Tensor) -> Tensor:
    """One Newton–Schulz step towards the nearest orthonormal-column matrix, X(3I − XᵀX)/2."""
    gram = x.T @ x
    return torch.addmm(x, x, torch.eye(gram.shape[0], device=x.device) - gram, alpha=0.5)


@dataclass(frozen=True)
class CLOSConfig(ReplayConfig):
    """Options of ORTHOG-SUBSPACE: its replay's, as ER's (the subspace rank is
    trunk_out // num_tasks, as in the paper's equal split of the feature space)."""

    variant: str = "paper"
    """"paper": orthonormal init and the exact Cayley retraction of Adam's step for every
    task. "authors": Xavier init, plain Adam for the first task, then Adam on the heads and
    the authors' Cayley SGD on the trunk (the module doc). With it the authors also replay
    as ``replay="authors"`` (set both, as the paper-code preset does)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_options(self, variant=one_of("paper", "authors"))


@register("clos", config=CLOSConfig, category="gradient")
class OrthogSubspace(ReplayMethod):
    """Per-task orthogonal feature subspaces, a Stiefel-manifold trunk, and replay."""

    config: CLOSConfig

    def __init__(self, config: CLOSConfig) -> None:
        super().__init__(config)
        self.actor: SubspaceActor | None = None
        self._weights: list[Tensor] = []
        self._before: list[Tensor] = []
        self._grads: list[Tensor] = []

    def build_actor(self, spec: ActorSpec) -> Actor:
        self.actor = SubspaceActor(spec, "xavier" if self.config.variant == "authors"
                                   else "orthogonal")
        return self.actor

    def transform_grads(self, params: list[Tensor], ctx: TaskContext) -> None:
        if self.config.variant == "authors":
            self._take_trunk_grads(ctx)
            return
        # Keep X before Adam's step: the step D is read off as (after − before).
        if not self._weights:
            self._weights = self._actor().stiefel_weights()
            self._before = [w.detach().clone() for w in self._weights]
        else:
            torch._foreach_copy_(self._before, self._weights)

    def _take_trunk_grads(self, ctx: TaskContext) -> None:
        """Authors' variant after the first task: move the trunk's gradients out of Adam's
        reach (a None grad is skipped), for the Cayley SGD step after it."""
        self._weights, self._grads = [], []
        if ctx.task == ctx.seen_tasks[0]:
            return
        for layer in self._actor().trunk:
            if isinstance(layer, nn.Linear) and layer.weight.grad is not None:
                self._weights.append(layer.weight)
                self._grads.append(layer.weight.grad)
                layer.weight.grad = None

    @torch.no_grad()
    def after_update(self, ctx: TaskContext) -> None:
        if self.config.variant == "authors":
            lr = ctx.agent.config.actor_lr
            for w, g in zip(self._weights, self._grads, strict=True):
                w.copy_(authors_cayley_step(w, g, lr))
            self._weights, self._grads = [], []
            return
        steps = torch._foreach_sub(self._weights, self._before)
        clean_up = (ctx.agent.num_updates + 1) % REORTHONORMALISE_EVERY == 0
        for w, x, d in zip(self._weights, self._before, steps, strict=True):
            y = cayley_retraction(x, d)
            w.copy_(newton_schulz(y) if clean_up else y)

    def _actor(self) -> SubspaceActor:
        if self.actor is None:
            raise RuntimeError("clos acts through its own actor; build the agent with it")
        return self.actor
