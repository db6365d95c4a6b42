"""PackNet (Mallya & Lazebnik, CVPR 2018), as Continual World adapts it to SAC.

Every trunk weight is free or owned by the task that kept it. Task t trains the free weights
(owned ones are read but restored after every optimiser step, so they stay bitwise fixed).
When task t ends:

1. prune: of the layer's free weights, task t keeps the ⌈n_free / (K − t)⌉ of largest
   magnitude (Continual World's equal split of what is left among the K − t remaining tasks;
   the last task keeps all); the rest are set to 0 and stay free;
2. retrain: ⌈retrain_fraction × (task t's updates)⌉ further SAC updates of task t (its
   buffer, critic and head as in training) with only its kept weights trainable;
3. freeze: those weights now belong to t.

Task j's forward pass reads the weights owned by tasks ≤ j only (the rest masked to 0) once j
has ended; the task in training, and tasks not yet trained, read every weight (owned ≤ t − 1
plus the free ones). Heads stay one per task. The retraining updates run inside ``after_task``:
they take no environment steps, so they are not counted in the step budget (Continual World
counts them in it; this engine gives a method no say over the budget).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lrlbench.methods.common import FRACTION, MEMORY_CAP, MIB, check_options
from lrlbench.methods.registry import register
from lrlbench.sac.hooks import Method, TaskContext
from lrlbench.sac.networks import Actor, ActorSpec

FREE = 255
"""Owner value of a weight no task has kept (owners are uint8, so at most 255 tasks)."""


class PackNetActor(Actor):
    """The default actor plus, per trunk Linear, a uint8 owner map, and which tasks ended.

    Both are buffers, so they travel in the actor's state dict (checkpoints)."""

    def __init__(self, spec: ActorSpec) -> None:
        super().__init__(spec)
        if spec.num_tasks >= FREE:
            raise ValueError(f"packnet supports at most {FREE - 1} tasks, got {spec.num_tasks}")
        self.linears = [m for m in self.trunk if isinstance(m, nn.Linear)]
        for i, layer in enumerate(self.linears):
            self.register_buffer(f"owner{i}", torch.full_like(layer.weight, FREE,
                                                              dtype=torch.uint8))
        self.register_buffer("finished", torch.zeros(spec.num_tasks, dtype=torch.bool))
        self._finished: set[int] = set()  # host copy of `finished`, read by every forward
        self.register_load_state_dict_post_hook(lambda module, _keys: module.refresh())

    def refresh(self) -> None:
        """Re-read the host copy of `finished` (after a load, or a task's end)."""
        self._finished = {int(t) for t in torch.nonzero(self.finished).flatten()}

    @property
    def owners(self) -> list[Tensor]:
        """Owner map of each trunk Linear's weight (FREE where no task kept it)."""
        return [getattr(self, f"owner{i}") for i in range(len(self.linears))]

    def task_weights(self, task: int) -> list[Tensor]:
        """The trunk weights ``task`` reads: owned by tasks ≤ it once it ended, else all."""
        if task not in self._finished:
            return [m.weight for m in self.linears]
        return [m.weight * (o <= task) for m, o in zip(self.linears, self.owners, strict=True)]

    def features(self, obs: Tensor, task: int) -> Tensor:
        if task not in self._finished:
            return self.trunk(obs)
        x, weights = obs, iter(self.task_weights(task))
        for module in self.trunk:
            x = F.linear(x, next(weights)) if isinstance(module, nn.Linear) else module(x)
        return x


@dataclass(frozen=True)
class PackNetConfig:
    """Options of PackNet."""

    retrain_fraction: float = 0.1
    """Retraining updates after pruning, as a fraction of the task's training updates
    (rounded up); Continual World retrains for 10% of a task's steps."""
    memory_cap_mb: float | None = None
    """Cap in MiB on the owner maps (one byte per trunk weight, whatever the number of
    tasks); None: no cap. Checked when the first task begins."""

    def __post_init__(self) -> None:
        check_options(self, retrain_fraction=FRACTION, memory_cap_mb=MEMORY_CAP)


@register("packnet", config=PackNetConfig, category="expansion")
class PackNet(Method):
    """Magnitude pruning after each task; kept weights are frozen and masked per task."""

    config: PackNetConfig

    def __init__(self, config: PackNetConfig) -> None:
        super().__init__(config)
        self.actor: PackNetActor | None = None
        self.task_updates = 0
        """Training updates of the current task so far (retraining excluded)."""
        self._retraining: int | None = None
        # W ← W ⊙ trainable + held after each step (None while no weight is held).
        self._trainable: list[Tensor] | None = None
        self._held: list[Tensor] = []

    def build_actor(self, spec: ActorSpec) -> Actor:
        self.actor = PackNetActor(spec)
        return self.actor

    def _actor(self) -> PackNetActor:
        if self.actor is None:
            raise RuntimeError("packnet acts through its own actor; build the agent with it")
        return self.actor

    def _hold(self, trainable: list[Tensor] | None) -> None:
        """Set which trunk weights may change; the others keep their current values."""
        actor = self._actor()
        if trainable is None or all(bool(t.all()) for t in trainable):
            self._trainable, self._held = None, []
            return
        weights = [m.weight.detach() for m in actor.linears]
        self._trainable = [t.to(w.dtype) for t, w in zip(trainable, weights, strict=True)]
        self._held = [w * ~t for w, t in zip(weights, trainable, strict=True)]

    def before_task(self, ctx: TaskContext) -> None:
        cap, actor = self.config.memory_cap_mb, self._actor()
        if cap is not None:
            needed = sum(o.numel() for o in actor.owners)
            if needed > cap * MIB:
                raise ValueError(f"packnet: memory_cap_mb={cap} is too small for its owner "
                                 f"maps ({needed / MIB:.3f} MiB)")
        self.task_updates = 0
        self._hold([o == FREE for o in actor.owners])

    @torch.no_grad()
    def after_update(self, ctx: TaskContext) -> None:
        if self._retraining is None:
            self.task_updates += 1
        if self._trainable is not None:
            weights = [m.weight for m in self._actor().linears]
            torch._foreach_mul_(weights, self._trainable)
            torch._foreach_add_(weights, self._held)

    def after_task(self, ctx: TaskContext) -> None:
        actor, task = self._actor(), ctx.task
        remaining = actor.spec.num_tasks - task
        with torch.no_grad():
            for layer, owner in zip(actor.linears, actor.owners, strict=True):
                free = owner == FREE
                n_keep = math.ceil(int(free.sum()) / max(remaining, 1))
                magnitude = torch.where(free, layer.weight.abs(), -1.0).view(-1)
                kept = magnitude.topk(n_keep).indices
                owner.view(-1)[kept] = task
                layer.weight.masked_fill_(owner == FREE, 0.0)
        self._hold([o == task for o in actor.owners])
        self._retraining = task
        try:
            for _ in range(math.ceil(self.config.retrain_fraction * self.task_updates)):
                ctx.agent.update(task, metrics=False)
        finally:
            self._retraining = None
        actor.finished[task] = True
        actor.refresh()
        self._hold([o == FREE for o in actor.owners])

    def memory_bytes(self) -> dict[int, int]:
        actor = self._actor()
        finished = [t for t in range(actor.spec.num_tasks) if bool(actor.finished[t])]
        return {t: sum(int((o == t).sum()) for o in actor.owners) for t in finished}

    def state_dict(self) -> dict[str, Any]:
        return {"task_updates": self.task_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        # The owner maps came back with the actor; the held values are its current weights.
        self.task_updates = state["task_updates"]
        self._hold([o == FREE for o in self._actor().owners])
