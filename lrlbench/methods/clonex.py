"""ClonEx-SAC (Wołczyk et al., NeurIPS 2022, "Disentangling Transfer in Continual RL").

Two parts of the paper, on the actor:

1. Behavioural cloning (their "BC" regulariser). When task k ends, ``memory_per_task``
   observations of its buffer (a uniform subset) are kept with the policy's outputs on them,
   μ_k(s) and log σ_k(s) of its Gaussian (before tanh). Every later update adds

       c · (1/K) Σ_k mean_s KL( π_θ,k(·|s) ‖ π*_k(·|s) )

   over ⌈B/K⌉ rows from each of the K past tasks, each through its own head. The KL of the
   diagonal Gaussians is in closed form and equals that of the squashed policies (tanh is a
   bijection, and a KL is invariant under one).
2. Exploration by the best past policy: during a new task's uniform-random phase
   (``SACConfig.random_steps``), each past head in turn acts (its stochastic policy) for a
   probe window of ``probe_steps``; the head with the highest summed reward on its window
   then acts for the rest of the phase. The probe episodes are the task's own training
   steps: they count in its step budget and fill its buffer.

Not implemented: the critic regularisation towards stored Q values (here every task has its
own critic, which is never trained after its task, so there is nothing to regularise); the
paper's probe on separate evaluation episodes (this engine gives a method no environment);
copying the best head into the new one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from lrlbench.methods.common import (
    BOOL,
    MEMORY_CAP,
    NON_NEGATIVE,
    POSITIVE_INT,
    cap_bytes,
    check_options,
)
from lrlbench.methods.registry import register
from lrlbench.sac.hooks import Method, TaskContext
from lrlbench.sac.networks import Actor
from lrlbench.sac.replay import Batch


@dataclass(frozen=True)
class ClonExConfig:
    """Options of ClonEx-SAC."""

    memory_per_task: int = 10_000
    """Observations (with their policy outputs) kept per past task; the paper's and
    Continual World's 10,000."""
    bc_batch_size: int = 128
    """Cloned rows per update, ⌈this / K⌉ from each of the K past tasks; Continual World's
    batch of 128."""
    bc_coef: float = 1.0
    """c, the weight of the cloning KL (the paper's policy regularisation coefficient)."""
    exploration: bool = True
    """Explore a new task with the best past head instead of uniform actions."""
    probe_steps: int = 80
    """Steps each past head acts on a new task to rank them (two 40-step episodes; keep it a
    multiple of the episode length). Shrunk to fit the random phase: each past head gets at
    most random_steps // K of it."""
    memory_cap_mb: float | None = None
    """Cap in MiB on all stored rows together; None: no cap. Memories shrink evenly."""

    def __post_init__(self) -> None:
        check_options(self, memory_per_task=POSITIVE_INT, bc_batch_size=POSITIVE_INT,
                      bc_coef=NON_NEGATIVE, exploration=BOOL, probe_steps=POSITIVE_INT,
                      memory_cap_mb=MEMORY_CAP)


def gaussian_kl(mean: Tensor, log_std: Tensor, ref_mean: Tensor, ref_log_std: Tensor
                ) -> Tensor:
    """KL(N(mean, σ²) ‖ N(ref_mean, σ_ref²)) of diagonal Gaussians, summed over the last dim.

    The same KL as `lrlbench.runner.drift.gaussian_kl` (the drift measure) in other arithmetic:
    sharing one would move ClonEx's loss or the stored drift in the last bits, so each keeps
    its own and both are tested against torch.distributions."""
    ratio = (2.0 * (log_std - ref_log_std)).exp()
    gap = (mean - ref_mean).square() * (-2.0 * ref_log_std).exp()
    return (ref_log_std - log_std + 0.5 * (ratio + gap - 1.0)).sum(-1)


@register("clonex", config=ClonExConfig, category="memory")
class ClonEx(Method):
    """Behavioural cloning of past tasks' policies and best-past-policy exploration."""

    config: ClonExConfig

    def __init__(self, config: ClonExConfig) -> None:
        super().__init__(config)
        self.rows: dict[int, Tensor] = {}
        """Per past task: (n, obs + 2·act) rows [obs | μ | log σ], in the order tasks ended."""
        self.best: dict[int, int] = {}
        """Task → the past head that explores it, once its probe is over."""
        self._stacked: tuple[tuple[int, ...], Tensor, Tensor, Tensor] | None = None

    # ----------------------------------------------------------------- memory
    def after_task(self, ctx: TaskContext) -> None:
        agent, buffer = ctx.agent, ctx.agent.buffers[ctx.task]
        n = min(self.config.memory_per_task, len(buffer))
        if n == 0:
            return
        idx = torch.randperm(len(buffer), generator=agent.generator, device=buffer.device)[:n]
        obs = buffer.obs.index_select(0, idx)
        with torch.no_grad():
            mean, log_std = agent.actor.head(agent.actor.features(obs, ctx.task), ctx.task)
        self.rows[ctx.task] = torch.cat([obs, mean, log_std], dim=-1)
        self._enforce_cap()
        self._stacked = None

    def _enforce_cap(self) -> None:
        cap = cap_bytes(self.config.memory_cap_mb)
        if cap is None:
            return
        row_bytes = next(iter(self.rows.values()))[0].nbytes
        keep = cap // (row_bytes * len(self.rows))
        if keep == 0:
            raise ValueError(f"clonex: memory_cap_mb={self.config.memory_cap_mb} cannot hold "
                             f"one row for each of {len(self.rows)} tasks")
        self.rows = {t: r[:keep] for t, r in self.rows.items()}

    def _table(self, tasks: tuple[int, ...]) -> tuple[Tensor, Tensor, Tensor]:
        """The rows of ``tasks`` zero-padded into one (K·L, width) table, sizes and offsets."""
        if self._stacked is None or self._stacked[0] != tasks:
            memories = [self.rows[k] for k in tasks]
            longest, width = max(len(m) for m in memories), memories[0].shape[1]
            table = memories[0].new_zeros(len(tasks), longest, width)
            for row, m in zip(table, memories, strict=True):
                row[: len(m)] = m
            sizes = torch.tensor([float(len(m)) for m in memories], device=table.device)
            offsets = torch.arange(len(tasks), device=table.device) * longest
            self._stacked = (tasks, table.view(-1, width), sizes, offsets)
        return self._stacked[1], self._stacked[2], self._stacked[3]

    # ----------------------------------------------------------------- cloning
    def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
        past = tuple(k for k in self.rows if k != ctx.task)
        if not past:
            return {}
        table, sizes, offsets = self._table(past)
        per_task = -(-self.config.bc_batch_size // len(past))
        u = torch.rand(len(past), per_task, generator=ctx.agent.generator, device=table.device)
        idx = (u * sizes.unsqueeze(1)).long() + offsets.unsqueeze(1)
        rows = table.index_select(0, idx.view(-1)).view(len(past), per_task, -1)
        act = actor.spec.act_dim
        obs, ref_mean, ref_log_std = rows.split([rows.shape[-1] - 2 * act, act, act], dim=-1)
        with ctx.agent.autocast():
            features = actor.stacked_features(obs, past)
            mean, log_std = actor.stacked_head(features, past)
        kl = gaussian_kl(mean, log_std, ref_mean, ref_log_std).mean()
        return {"clonex": self.config.bc_coef * kl}

    # ----------------------------------------------------------------- exploration
    def exploration_task(self, ctx: TaskContext) -> int | None:
        past = [k for k in self.rows if k != ctx.task]
        if not self.config.exploration or not past:
            return None
        if ctx.task in self.best:
            return self.best[ctx.task]
        agent, buffer = ctx.agent, ctx.agent.buffers[ctx.task]
        window = min(self.config.probe_steps, agent.config.random_steps // len(past),
                     buffer.capacity // len(past))
        if window == 0:
            return None
        step, probe = buffer.num_added, window * len(past)
        if step < probe:
            return past[step // window]
        returns = buffer.reward[:probe].view(len(past), window).sum(1)
        self.best[ctx.task] = past[int(returns.argmax())]
        return self.best[ctx.task]

    # ----------------------------------------------------------------- state
    def memory_bytes(self) -> dict[int, int]:
        return {t: r.nbytes for t, r in self.rows.items()}

    def state_dict(self) -> dict[str, Any]:
        return {"tasks": list(self.rows), "rows": list(self.rows.values()),
                "best": [[t, b] for t, b in self.best.items()]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.rows = dict(zip(state["tasks"], state["rows"], strict=True))
        self.best = {t: b for t, b in state["best"]}
        self._stacked = None
