"""Actor and critic networks of the multi-head SAC engine.

The actor is one shared trunk with an affine head per task (theta = theta_c U theta_s^i);
critics are per task. Lifelong methods act on the actor only, so the actor exposes its trunk
features and per-task heads separately.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lrlbench.sac.config import SACConfig

_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class ActorSpec:
    """What a lifelong method needs to know to build an actor with the engine's interface."""

    obs_dim: int
    act_dim: int
    num_tasks: int
    hidden: tuple[int, ...]
    trunk_out: int
    log_std_min: float
    log_std_max: float
    single_head: bool = False
    """One head module shared by every task (``SACConfig.single_head``)."""

    @classmethod
    def from_config(
        cls, obs_dim: int, act_dim: int, num_tasks: int, config: SACConfig
    ) -> ActorSpec:
        """The spec of the default actor for a given config."""
        return cls(
            obs_dim=obs_dim,
            act_dim=act_dim,
            num_tasks=num_tasks,
            hidden=config.actor_hidden,
            trunk_out=config.trunk_out,
            log_std_min=config.log_std_min,
            log_std_max=config.log_std_max,
            single_head=config.single_head,
        )


def build_trunk(spec: ActorSpec) -> nn.Sequential:
    """The paper's shared trunk: bias-free Linear+ReLU layers obs -> hidden... -> trunk_out."""
    dims = (spec.obs_dim, *spec.hidden, spec.trunk_out)
    layers: list[nn.Module] = []
    for fan_in, fan_out in itertools.pairwise(dims):
        layers += [nn.Linear(fan_in, fan_out, bias=False), nn.ReLU()]
    return nn.Sequential(*layers)


def squashed_gaussian(mean: Tensor, log_std: Tensor, noise: Tensor) -> tuple[Tensor, Tensor]:
    """Reparameterised tanh(N(mean, std)) sample and its log-density in action space.

    ``noise`` is standard normal, drawn by the caller from its own generator. The tanh
    correction log(1 − tanh(u)²) is computed as 2(log 2 − u − softplus(−2u)), which stays
    finite where tanh(u) rounds to ±1; constants are folded so the density costs ten ops.
    """
    u = torch.addcmul(mean, log_std.exp(), noise)
    # Per dimension: −log p = ½ε² + log σ + ½ log 2π + 2 log 2 − 2(u + softplus(−2u)).
    per_dim = torch.addcmul(log_std, noise, noise, value=0.5)
    per_dim = torch.add(per_dim, u + F.softplus(-2.0 * u), alpha=-2.0)
    constant = (_HALF_LOG_2PI + 2.0 * _LOG2) * mean.shape[-1]
    return torch.tanh(u), -constant - per_dim.sum(dim=-1)


class Actor(nn.Module):
    """Shared trunk + per-task heads; a task's pass touches only that task's head.

    Task i's head is ``heads[i]``, one ``Linear(trunk_out, 2 * act_dim)`` whose first
    ``act_dim`` outputs are the mean head and the rest the log-std head: the same two affine
    maps, computed in one matmul (at paper shapes two 9-wide matmuls cost about as much as one
    18-wide one). Heads live in a ModuleList so other tasks' heads keep ``grad=None`` and Adam
    skips them (a stacked parameter would get zero grads that Adam's momentum still acts on).
    A method may pass its own ``trunk`` (any module mapping obs to ``spec.trunk_out``
    features) or subclass this to change what the heads read. With ``spec.single_head``
    every entry of ``heads`` is the same module (``parameters()`` lists it once), so code
    that indexes ``heads[task]`` works unchanged in the task-agnostic setting.
    """

    def __init__(self, spec: ActorSpec, trunk: nn.Module | None = None) -> None:
        super().__init__()
        self.spec = spec
        self.trunk = build_trunk(spec) if trunk is None else trunk
        if spec.single_head:
            shared = nn.Linear(spec.trunk_out, 2 * spec.act_dim)
            self.heads = nn.ModuleList(shared for _ in range(spec.num_tasks))
        else:
            self.heads = nn.ModuleList(
                nn.Linear(spec.trunk_out, 2 * spec.act_dim) for _ in range(spec.num_tasks)
            )

    def features(self, obs: Tensor, task: int) -> Tensor:
        """What ``task``'s head reads: the shared trunk's output. Methods that give each task
        its own view of the trunk (Oracle, CLOS, APD) override this one method."""
        return self.trunk(obs)

    def head(self, features: Tensor, task: int) -> tuple[Tensor, Tensor]:
        """Mean and clamped log-std of ``task``'s Gaussian, in fp32 even under autocast."""
        mean, log_std = self.heads[task](features).float().chunk(2, dim=-1)
        return mean, log_std.clamp(self.spec.log_std_min, self.spec.log_std_max)

    def stacked_features(self, obs: Tensor, tasks: Sequence[int]) -> Tensor:
        """``features`` of K tasks at once: row block k of ``obs`` (K, m, obs) as task
        ``tasks[k]`` sees it, (K, m, trunk_out). One trunk pass for all rows when the features
        do not depend on the task; an actor whose ``features`` does and that wants one batched
        pass (CLOS) overrides this too, else it falls back to one pass per task."""
        if type(self).features is Actor.features:
            k, m, _ = obs.shape
            return self.trunk(obs.view(k * m, -1)).view(k, m, -1)
        return torch.stack([self.features(o, t) for o, t in zip(obs, tasks, strict=True)])

    def stacked_head(self, features: Tensor, tasks: Sequence[int]) -> tuple[Tensor, Tensor]:
        """``head`` of K tasks in one batched matmul: block k of ``features`` (K, m, F)
        through head ``tasks[k]``; mean and clamped log-std (K, m, act), in fp32."""
        heads = [self.heads[t] for t in tasks]
        weight = torch.stack([h.weight for h in heads]).transpose(1, 2)
        bias = torch.stack([h.bias for h in heads]).unsqueeze(1)
        mean, log_std = torch.baddbmm(bias, features, weight).float().chunk(2, dim=-1)
        return mean, log_std.clamp(self.spec.log_std_min, self.spec.log_std_max)

    def sample(self, obs: Tensor, task: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
        """A reparameterised action in [-1, 1] and its log-probability, noise from ``generator``."""
        mean, log_std = self.head(self.features(obs, task), task)
        noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return squashed_gaussian(mean, log_std, noise)

    def deterministic(self, obs: Tensor, task: int) -> Tensor:
        """The policy's mode-like action tanh(mean), used for evaluation."""
        mean, _ = self.head(self.features(obs, task), task)
        return torch.tanh(mean)


class _TwinReadout(torch.autograd.Function):
    """The twins' last layer, q[k] = h[k] @ w[k] + c[k] with a single output unit.

    As a (B, H) @ (H, 1) batched matmul MKL takes a slow path (~150 µs at paper shapes, for
    0.3 MFLOP); computed as the row-vector product wᵀhᵀ, with a hand-written backward
    (an outer product by broadcasting and another row-vector product), forward and backward
    together cost about a third of autograd's version. It always runs in the weights' dtype
    (fp32), also under bf16 autocast: Q values of ~100 would otherwise be rounded to ±0.5.
    Shapes: h (2, B, H), w (2, H, 1), c (2, 1, 1) -> (2, B).
    """

    @staticmethod
    def forward(ctx: Any, h: Tensor, w: Tensor, c: Tensor) -> Tensor:
        h = h.to(w.dtype)
        ctx.save_for_backward(h, w)
        with torch.autocast(h.device.type, enabled=False):
            return torch.baddbmm(c, w.transpose(1, 2), h.transpose(1, 2)).squeeze(1)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        h, w = ctx.saved_tensors
        grad_h = grad_w = grad_c = None
        if ctx.needs_input_grad[0]:
            grad_h = grad.unsqueeze(-1) * w.transpose(1, 2)
        if ctx.needs_input_grad[1]:
            grad_w = torch.bmm(grad.unsqueeze(1), h).transpose(1, 2)
        if ctx.needs_input_grad[2]:
            grad_c = grad.sum(dim=1).view(-1, 1, 1)
        return grad_h, grad_w, grad_c


class TwinQ(nn.Module):
    """Both Q networks of one task in stacked weights, so each layer is one batched call.

    Layer i holds ``weights[i]`` of shape (2, fan_in, fan_out) and ``biases[i]`` of shape
    (2, 1, fan_out); initialised like ``nn.Linear`` (uniform in ±1/sqrt(fan_in)).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        dims = (obs_dim + act_dim, *hidden, 1)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(dims):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(
                nn.Parameter(torch.empty(2, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(nn.Parameter(torch.empty(2, 1, fan_out).uniform_(-bound, bound)))

    def forward(self, obs: Tensor, action: Tensor, detach_params: bool = False) -> Tensor:
        """Q1 and Q2 as a (2, batch) fp32 tensor (hidden layers follow autocast, if any).

        ``detach_params`` evaluates with detached weights: the actor loss then builds a graph
        only through the action, never through the critic's parameters.
        """
        weights, biases = list(self.weights), list(self.biases)
        if detach_params:
            weights, biases = [w.detach() for w in weights], [b.detach() for b in biases]
        x = torch.cat((obs, action), dim=-1).expand(2, -1, -1)
        return twin_mlp(x, weights, biases)


def twin_mlp(x: Tensor, weights: Sequence[Tensor], biases: Sequence[Tensor]) -> Tensor:
    """S stacked Q networks on stacked inputs x (S, B, in) -> (S, B): ReLU hidden layers, one
    batched matmul each, and the fp32 readout; ``weights[i]`` is (S, fan_in, fan_out)."""
    for w, b in zip(weights[:-1], biases[:-1], strict=True):
        x = torch.relu(torch.baddbmm(b, x, w))
    return _TwinReadout.apply(x, weights[-1], biases[-1])


class StackedTwinQ:
    """K tasks' twin critics as one frozen batched network (detached copies of the weights).

    Layer i is one (2K, fan_in, fan_out) tensor, task-major like ``TwinQ`` stacks its twins,
    so evaluating every past task's critic costs one batched matmul per layer. A snapshot:
    rebuild it after any of the K critics trains.
    """

    def __init__(self, critics: Sequence[TwinQ]) -> None:
        self.weights = [torch.stack([c.weights[i].detach() for c in critics]).flatten(0, 1)
                        for i in range(len(critics[0].weights))]
        self.biases = [torch.stack([c.biases[i].detach() for c in critics]).flatten(0, 1)
                       for i in range(len(critics[0].biases))]

    def min_q(self, obs: Tensor, action: Tensor) -> Tensor:
        """min(Q1, Q2) of each task's own critic, (K, m), for obs (K, m, obs) and action
        (K, m, act)."""
        k, m, _ = obs.shape
        x = torch.cat((obs, action), dim=-1)
        x = x.unsqueeze(1).expand(-1, 2, -1, -1).reshape(2 * k, m, -1)
        q = twin_mlp(x, self.weights, self.biases).view(k, 2, m)
        return torch.minimum(q[:, 0], q[:, 1])


def xavier_init(actor: Actor | None, critics: Sequence[TwinQ]) -> None:
    """Xavier-uniform weights (gain 1) as the paper authors initialise every ``nn.Linear``:
    the actor's trunk layers (None: an actor of a method's own, left alone), each head's mean
    and log-std halves as the two ``Linear(F, act)`` they are there, and each of the twin
    critics' layers; biases are left as they are."""
    with torch.no_grad():
        for critic in critics:
            for weight in critic.weights:
                _, fan_in, fan_out = weight.shape
                bound = math.sqrt(6.0 / (fan_in + fan_out))
                weight.uniform_(-bound, bound)
        if actor is None:
            return
        for layer in actor.trunk:
            if isinstance(layer, nn.Linear):
                nn.init.xavier_uniform_(layer.weight)
        for head in dict.fromkeys(actor.heads):  # one module when the head is shared
            for half in head.weight.chunk(2):
                nn.init.xavier_uniform_(half)
