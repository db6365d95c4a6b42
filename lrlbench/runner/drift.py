"""Policy drift: how far a task's policy moved between the end of its own training and the end
of the sequence, measured on fixed states of that task.

The paper's point (§7) is that a return can collapse while the policy moves little, and the
reverse; drift separates the two. When task j ends, `snapshot` keeps `n` of its states (evenly
spaced rows of its replay buffer: no random draw, so training is untouched) with the policy's
Gaussian there; at the end of the sequence, `measure` compares head j's Gaussian on the same
states with the kept one. KL(π_j ‖ π_K) of the pre-tanh diagonal Gaussians equals the KL of
the squashed (tanh) distributions, since tanh is a bijection; the action distance is the mean
Euclidean distance between the deterministic actions tanh(μ).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from lrlbench.sac.agent import SACAgent

DRIFT_STATES = 256


@dataclass(frozen=True)
class DriftRow:
    """The drift of task `task_index`'s policy over the rest of the sequence."""

    task_index: int
    task_id: str
    kl: float
    """Mean over the states of KL(π at the end of task j ‖ π at the end of the sequence)."""
    action_distance: float
    """Mean ‖tanh μ_j(s) − tanh μ_K(s)‖₂ over the states."""
    n_states: int


def snapshot(agent: SACAgent, task: int, n: int = DRIFT_STATES) -> dict[str, Tensor]:
    """`n` evenly spaced states of `task`'s buffer and the policy's Gaussian on them."""
    buffer = agent.buffers[task]
    rows = torch.linspace(0, len(buffer) - 1, min(n, len(buffer))).round().long()
    obs = buffer.obs[rows.to(buffer.obs.device)].float().clone()
    mean, log_std = _gaussian(agent, obs, task)
    return {"obs": obs, "mean": mean, "log_std": log_std}


def measure(agent: SACAgent, kept: dict[str, Tensor], task: int) -> tuple[float, float]:
    """(mean KL, mean action distance) between the kept Gaussian and today's, for `task`."""
    mean, log_std = _gaussian(agent, kept["obs"], task)
    kl = gaussian_kl(kept["mean"], kept["log_std"], mean, log_std)
    distance = (torch.tanh(kept["mean"]) - torch.tanh(mean)).norm(dim=-1)
    return float(kl.mean()), float(distance.mean())


def gaussian_kl(mean_p: Tensor, log_std_p: Tensor, mean_q: Tensor, log_std_q: Tensor
                ) -> Tensor:
    """KL(p ‖ q) of diagonal Gaussians, summed over the last dimension:
    Σ log σ_q/σ_p + (σ_p² + (μ_p − μ_q)²) / (2σ_q²) − ½."""
    var_p, var_q = (2 * log_std_p).exp(), (2 * log_std_q).exp()
    return (log_std_q - log_std_p + (var_p + (mean_p - mean_q).square()) / (2 * var_q)
            - 0.5).sum(dim=-1)


def _gaussian(agent: SACAgent, obs: Tensor, task: int) -> tuple[Tensor, Tensor]:
    with torch.inference_mode():
        mean, log_std = agent.actor.head(agent.actor.features(obs, task), task)
    return mean.float().clone(), log_std.float().clone()
