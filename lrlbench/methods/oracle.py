"""The upper reference: an independent actor (trunk and head) and critic per task, each trained
from scratch, so nothing is shared and nothing can be forgotten."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor, nn

from lrlbench.methods.registry import register
from lrlbench.sac.hooks import Method
from lrlbench.sac.networks import Actor, ActorSpec, build_trunk


class SeparateTrunksActor(Actor):
    """One trunk per task; task i's head reads only trunk i. `trunk` is task 0's."""

    def __init__(self, spec: ActorSpec) -> None:
        trunks = nn.ModuleList(build_trunk(spec) for _ in range(spec.num_tasks))
        super().__init__(spec, trunk=trunks[0])
        self.trunks = trunks

    def features(self, obs: Tensor, task: int) -> Tensor:
        return self.trunks[task](obs)


@dataclass(frozen=True)
class OracleConfig:
    """The oracle has no options: it is SAC trained independently on every task."""


@register("oracle", config=OracleConfig, category="baseline")
class Oracle(Method):
    """An independent SAC actor and critic per task, trained from scratch."""

    def build_actor(self, spec: ActorSpec) -> Actor:
        return SeparateTrunksActor(spec)
