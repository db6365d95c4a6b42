"""Tiny episodic memories (Chaudhry et al. 2019) and the methods built on them.

When a task ends, a uniform random subset of its replay buffer (drawn without replacement from
the agent's generator) is copied into that task's memory; the full buffer is not touched again.
A byte cap shrinks every memory evenly (truncating a uniform subset keeps it uniform), so the
total never exceeds it however many tasks follow. ``EpisodicMemoryMethod`` is that lifecycle
(fill at task end, bytes, checkpoints) for A-GEM, GEM, ER and CLOS; ``ReplayMethod`` adds the
replayed past-task actor loss of ER, which CLOS builds on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from lrlbench.methods.common.validate import (
    MEMORY_CAP,
    POSITIVE_INT,
    cap_bytes,
    check_options,
    one_of,
)
from lrlbench.sac.hooks import Method, TaskContext
from lrlbench.sac.networks import Actor
from lrlbench.sac.replay import Batch, ReplayBuffer


class StackedObs:
    """Some memories' observations in one zero-padded (K·L, obs) table, L the longest memory,
    so a stratified draw from all K is one gather."""

    def __init__(self, memories: list[ReplayBuffer]) -> None:
        longest = max(len(m) for m in memories)
        device, obs_dim = memories[0].device, memories[0].obs_dim
        obs = torch.zeros(len(memories), longest, obs_dim, device=device)
        for row, m in zip(obs, memories, strict=True):
            row[: len(m)] = m.obs[: len(m)]
        self.obs = obs.view(-1, obs_dim)
        self.sizes = torch.tensor([float(len(m)) for m in memories], device=device)
        self.offsets = torch.arange(len(memories), device=device) * longest

    def sample(self, per_task: int, generator: torch.Generator) -> Tensor:
        """(K, per_task, obs) observations, uniform with replacement within each memory."""
        k = len(self.sizes)
        u = torch.rand(k, per_task, generator=generator, device=self.obs.device)
        idx = (u * self.sizes.unsqueeze(1)).long() + self.offsets.unsqueeze(1)
        return self.obs.index_select(0, idx.view(-1)).view(k, per_task, -1)


class EpisodicMemory:
    """One small buffer per finished task; read through ``sample``, ``whole`` and ``stacked``."""

    def __init__(self, per_task: int, cap_bytes: int | None = None) -> None:
        if per_task <= 0:
            raise ValueError(f"memory per task must be > 0 transitions, got {per_task}")
        if cap_bytes is not None and cap_bytes <= 0:
            raise ValueError(f"memory cap must be > 0 bytes, got {cap_bytes}")
        self.per_task, self.cap_bytes = per_task, cap_bytes
        self._memories: dict[int, ReplayBuffer] = {}
        self._stacked: tuple[tuple[int, ...], StackedObs] | None = None

    @property
    def tasks(self) -> list[int]:
        """Tasks with a memory, in the order they were stored."""
        return list(self._memories)

    def store(self, task: int, buffer: ReplayBuffer, generator: torch.Generator) -> None:
        """Keep a uniform subset of `buffer` as `task`'s memory, then enforce the cap."""
        n = min(self.per_task, len(buffer))
        if n == 0:
            return
        idx = torch.randperm(len(buffer), generator=generator, device=buffer.device)[:n]
        memory = ReplayBuffer(buffer.obs_dim, buffer.act_dim, n, buffer.device)
        rows = buffer.data.index_select(0, idx)
        memory.data.copy_(rows)
        memory.size = memory.num_added = n
        self._memories[task] = memory
        self._stacked = None
        self._enforce_cap()

    def _enforce_cap(self) -> None:
        if self.cap_bytes is None:
            return
        row_bytes = next(iter(self._memories.values())).nbytes_per_transition
        keep = self.cap_bytes // (row_bytes * len(self._memories))
        if keep == 0:
            raise ValueError(
                f"memory cap of {self.cap_bytes} bytes cannot hold one transition "
                f"for each of {len(self._memories)} tasks"
            )
        for task, memory in self._memories.items():
            if len(memory) > keep:
                small = ReplayBuffer(memory.obs_dim, memory.act_dim, keep, memory.device)
                small.data.copy_(memory.data[:keep])
                small.size = small.num_added = keep
                self._memories[task] = small

    def sample(self, task: int, batch_size: int, generator: torch.Generator) -> Batch:
        """``batch_size`` transitions of ``task``'s memory, uniform with replacement."""
        return self._memories[task].sample(batch_size, generator)

    def whole(self, task: int) -> Batch:
        """Every transition of ``task``'s memory (views, not copies)."""
        m = self._memories[task]
        n = len(m)
        return Batch(m.obs[:n], m.action[:n], m.reward[:n], m.next_obs[:n], m.terminated[:n])

    def stacked(self, tasks: Sequence[int]) -> StackedObs:
        """The observations of ``tasks``' memories stacked for one-gather sampling; cached
        until the memories change."""
        key = tuple(tasks)
        if self._stacked is None or self._stacked[0] != key:
            self._stacked = (key, StackedObs([self._memories[k] for k in key]))
        return self._stacked[1]

    def nbytes(self) -> dict[int, int]:
        """Bytes kept per past task."""
        return {t: len(m) * m.nbytes_per_transition for t, m in self._memories.items()}

    def state_dict(self) -> dict[str, Any]:
        memories = self._memories.values()
        return {"tasks": self.tasks, "buffers": [m.state_dict() for m in memories],
                "devices": [str(m.device) for m in memories]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._memories = {}
        self._stacked = None
        for task, saved, device in zip(state["tasks"], state["buffers"], state["devices"],
                                       strict=True):
            memory = ReplayBuffer(saved["obs_dim"], saved["act_dim"], saved["capacity"], device)
            memory.load_state_dict(saved)
            self._memories[task] = memory


class EpisodicMemoryMethod(Method):
    """A method whose only past-task data is a tiny episodic memory per task, filled when each
    task ends. Its config has ``memory_per_task`` and ``memory_cap_mb``; ``memory_changed``
    is where a subclass drops what it derived from the memories."""

    def __init__(self, config: Any) -> None:
        super().__init__(config)
        self.memory = EpisodicMemory(config.memory_per_task, cap_bytes(config.memory_cap_mb))

    def keeps_memory(self) -> bool:
        """Whether this configuration reads episodic memories. The paper authors' variants
        read the full replay buffers instead and keep none: nothing is stored (no draws from
        the generator) and nothing is counted in ``memory_bytes``."""
        return True

    def past_tasks(self, ctx: TaskContext) -> list[int]:
        """The tasks trained before the current one, in the order they ended."""
        ended = self.memory.tasks if self.keeps_memory() else ctx.seen_tasks
        return [k for k in ended if k != ctx.task]

    def memory_changed(self) -> None:
        """Called after the memories were filled or restored."""

    def after_task(self, ctx: TaskContext) -> None:
        if self.keeps_memory():
            self.memory.store(ctx.task, ctx.agent.buffers[ctx.task], ctx.agent.generator)
            self.memory_changed()

    def memory_bytes(self) -> dict[int, int]:
        return self.memory.nbytes() if self.keeps_memory() else {}

    def state_dict(self) -> dict[str, Any]:
        return {"memory": self.memory.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.memory.load_state_dict(state["memory"])
        self.memory_changed()


@dataclass(frozen=True)
class ReplayConfig:
    """Options of replaying past tasks' memories (ER, and CLOS's replay)."""

    memory_per_task: int = 10_000
    """Transitions kept per past task. Continual World (Wołczyk et al. 2021) uses 10,000
    (episodic_mem_per_task) for its episodic-memory methods."""
    replay_batch_size: int = 128
    """Replayed transitions per update, ⌈this / K⌉ from each of the K past tasks. Continual
    World's episodic_batch_size = 128."""
    memory_cap_mb: float | None = None
    """Cap in MiB on all memories together; None: no cap. Memories shrink evenly (each stays
    a uniform subset) so the total never exceeds it."""
    replay: str = "memory"
    """"memory": the above. "authors": the paper authors' code (yangfanthu/ll_orthog, er.py
    lines 113-133): from the second task on, each update draws ONE task uniformly from the
    seen tasks {0..t}, the current one included, takes ``replay_batch_size`` rows of its full
    replay buffer and adds − min Q through its head and critic (no entropy term), weight 1.
    No episodic memory is kept."""

    def __post_init__(self) -> None:
        check_options(self, memory_per_task=POSITIVE_INT, replay_batch_size=POSITIVE_INT,
                      memory_cap_mb=MEMORY_CAP, replay=one_of("memory", "authors"))


class ReplayMethod(EpisodicMemoryMethod):
    """Adds (1/K) Σ_k L_k, the SAC actor loss of each of the K past tasks on a batch replayed
    from its memory (stratified, ⌈B/K⌉ rows each), to the actor loss, logged as ``er``."""

    config: ReplayConfig

    def keeps_memory(self) -> bool:
        return self.config.replay == "memory"  # the authors' replay reads the full buffers

    def replay_task(self, ctx: TaskContext) -> int | None:
        """The authors' replayed task: uniform over the seen tasks (current included), from
        the agent's numpy generator (no device sync); None during the first task."""
        seen = ctx.seen_tasks
        if len(seen) < 2:
            return None
        return seen[int(ctx.agent.np_rng.integers(len(seen)))]

    def replay_loss(self, ctx: TaskContext) -> Tensor | None:
        """The replayed loss on a fresh batch, or None while there is nothing to replay."""
        if self.config.replay == "authors":
            task = self.replay_task(ctx)
            if task is None:
                return None
            agent = ctx.agent
            batch = agent.buffers[task].sample(self.config.replay_batch_size, agent.generator)
            return agent.actor_loss(task, batch, entropy=False)
        past = self.past_tasks(ctx)
        if not past:
            return None
        per_task = -(-self.config.replay_batch_size // len(past))
        obs = self.memory.stacked(past).sample(per_task, ctx.agent.generator)
        return ctx.agent.past_actor_loss(past, obs)

    def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
        loss = self.replay_loss(ctx)
        return {} if loss is None else {"er": loss}
