"""The hook interface through which a lifelong-learning method shapes the SAC actor.

The engine owns it (``agent`` imports it; it imports nothing of ``agent`` at run time), so
methods depend on the engine and never the other way round.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

from torch import Tensor

from lrlbench.sac.networks import Actor, ActorSpec
from lrlbench.sac.replay import Batch

if TYPE_CHECKING:
    from lrlbench.sac.agent import SACAgent

HOOKS = ("actor_batch", "loss_terms", "transform_grads", "after_update", "exploration_task")
"""Per-update hooks and the per-step ``exploration_task``; the agent calls only those a
subclass overrides."""


@dataclass(slots=True)
class TaskContext:
    """What a hook may look at: the task being trained and the engine that trains it.

    Methods use the agent's public surface only: ``agent.actor``, ``agent.buffers[t]``,
    ``agent.config`` (the SAC settings), ``agent.generator`` (torch) and ``agent.np_rng``
    (numpy), ``agent.num_tasks``, ``agent.num_updates``, ``agent.autocast()``,
    ``agent.actor_loss(t, batch)`` (one task), ``agent.past_actor_loss(tasks, obs)`` (many
    tasks in one batched pass) and ``agent.update(t)`` (one SAC update: PackNet's
    retraining). One context object is reused and updated in place by the agent.
    """

    task: int
    """Index of the task being trained."""
    agent: SACAgent
    """The engine; gives access to the actor, critics, buffers and generators."""
    seen_tasks: list[int] = field(default_factory=list)
    """Tasks begun so far, in order, the current one included."""
    global_step: int = 0
    """Environment steps taken over all tasks."""


class Method:
    """A lifelong-learning method; this base class itself is plain SAC (no protection).

    Subclasses override only the hooks they need. The agent detects overrides once, at
    construction, so a hook left as is costs nothing per update. Order of calls:

    1. ``build_actor(spec)`` once, when the engine is built.
    2. ``before_task(ctx)`` when a task begins.
    3. Per update, after the critic step: ``actor_batch`` (after sampling, before the actor
       loss) -> ``loss_terms`` (added to the actor loss) -> actor backward ->
       ``transform_grads`` (before the actor optimiser step) -> actor step ->
       ``after_update``.
    During a task's uniform-random phase (``SACConfig.random_steps``), ``exploration_task``
    may name a task whose head's stochastic policy acts instead (ClonEx's exploration).
    4. ``after_task(ctx)`` at the task's last step.
    5. ``state_dict`` / ``load_state_dict`` whenever the engine is checkpointed / restored.

    A method is built from its config dataclass (see ``lrlbench.methods.registry``) and
    reports in ``memory_bytes`` what it keeps per past task (memories, anchors, Fisher).
    """

    name: ClassVar[str] = "sac"
    """Registry name, set by ``@register``."""
    trains: ClassVar[bool] = True
    """False for references that are only evaluated (the random agent)."""
    layout: ClassVar[str] = "sequence"
    """How a job of this method trains its order: "sequence" (task after task, the lifelong
    setting), "joint" (all tasks at once: the multi-task upper bound) or "single-task" (one
    job per task of the order: the reference runs)."""

    def __init__(self, config: Any = None) -> None:
        self.config = config

    def memory_bytes(self) -> dict[int, int]:
        """Bytes the method keeps for each past task (episodic memories, anchors, Fisher)."""
        return {}

    def build_actor(self, spec: ActorSpec) -> Actor | None:
        """Return a custom actor (same interface as ``Actor``), or None for the default."""
        return None

    def before_task(self, ctx: TaskContext) -> None:
        """Called when task ``ctx.task`` begins."""

    def actor_batch(self, batch: Batch, ctx: TaskContext) -> Batch:
        """Replace or extend the batch the actor loss sees (e.g. experience replay)."""
        return batch

    def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
        """Scalar terms added to the actor loss and logged by name (e.g. L2, EWC)."""
        return {}

    def transform_grads(self, params: list[Tensor], ctx: TaskContext) -> None:
        """Edit ``p.grad`` of the actor's parameters in place (e.g. A-GEM projection)."""

    def after_update(self, ctx: TaskContext) -> None:
        """Called after each actor optimiser step."""

    def exploration_task(self, ctx: TaskContext) -> int | None:
        """During ``ctx.task``'s uniform-random phase, the task whose head explores (its
        stochastic policy), or None for uniform actions; called once per environment step."""
        return None

    def after_task(self, ctx: TaskContext) -> None:
        """Called at the task's last step (e.g. to compute a Fisher or store anchors)."""

    def state_dict(self) -> dict[str, Any]:
        """Method state for checkpoints: plain tensors, containers and scalars only."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what ``state_dict`` returned."""


def overridden_hooks(method: Method) -> frozenset[str]:
    """The hooks of ``HOOKS`` (per update, and the per-step ``exploration_task``) that
    ``method``'s class overrides."""
    cls = type(method)
    return frozenset(name for name in HOOKS if getattr(cls, name) is not getattr(Method, name))
