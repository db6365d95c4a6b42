"""L2 and EWC: the penalty's value and gradient, the Fisher, online EWC, caps, checkpoints."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from conftest import SEQUENCE, run_lifelong
from torch import Tensor, nn

from lrlbench.methods.ewc import EWC, EWCConfig, diagonal_fisher
from lrlbench.methods.l2 import L2, L2Config
from lrlbench.methods.registry import get
from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig
from lrlbench.sac.hooks import Method
from lrlbench.sac.networks import Actor, ActorSpec

OBS, ACT, TASKS = 6, 3, 3
TINY = SACConfig(actor_hidden=(8,), trunk_out=7, critic_hidden=(16,), batch_size=16,
                 buffer_capacity=200, random_steps=0, learning_starts=16)



def make_agent(method: Method, seed: int = 0, dtype: torch.dtype = torch.float32) -> SACAgent:
    """A tiny agent whose task buffers hold 100 random transitions each."""
    agent = SACAgent(OBS, ACT, TASKS, TINY, seed=seed, method=method)
    agent.actor.to(dtype)
    rng = np.random.default_rng(seed)
    for buffer in agent.buffers:
        n = 100
        fields = (rng.uniform(-1, 1, (n, OBS)), rng.uniform(-1, 1, (n, ACT)),
                  rng.standard_normal(n), rng.uniform(-1, 1, (n, OBS)), np.zeros(n))
        for row in zip(*fields, strict=True):
            buffer.add(*row)
    return agent


def trunk(agent: SACAgent) -> list[Tensor]:
    return list(agent.actor.trunk.parameters())


def jitter(agent: SACAgent, scale: float = 0.3) -> None:
    """Move the trunk away from where it was, deterministically (the agent's generator)."""
    with torch.no_grad():
        for p in trunk(agent):
            p.add_(scale * torch.randn(p.shape, generator=agent.generator, dtype=p.dtype))


def finish_tasks(agent: SACAgent, tasks: range) -> None:
    """End each task with the trunk moved in between, so the anchors differ."""
    for task in tasks:
        agent.begin_task(task)
        jitter(agent)
        agent.end_task(task)
    jitter(agent)


def penalty(agent: SACAgent) -> Tensor:
    terms = agent.method.loss_terms(agent.actor, None, agent.context)  # type: ignore[arg-type]
    assert len(terms) == 1
    return next(iter(terms.values()))


def direct_penalty(agent: SACAgent, lam: float, anchors: list[list[Tensor]],
                   weights: list[list[Tensor]] | None) -> float:
    """(λ/2) Σ_k Σ_i w_k,i (θ_i − θ*_k,i)², summed naively in float64."""
    total = 0.0
    for k, anchor in enumerate(anchors):
        for i, (p, a) in enumerate(zip(trunk(agent), anchor, strict=True)):
            w = 1.0 if weights is None else weights[k][i].double()
            total += float((w * (p.detach().double() - a.double()).square()).sum())
    return 0.5 * lam * total



PENALTIES = [  # (name, options): a fresh instance per test
    pytest.param("l2", {"reg_coef": 3.0}, id="l2"),
    pytest.param("ewc", {"reg_coef": 3.0, "fisher_samples": 64}, id="ewc"),
    pytest.param("ewc", {"reg_coef": 3.0, "fisher_samples": 64, "online": True,
                         "online_decay": 0.5}, id="ewc-online"),
]


# --------------------------------------------------------------------------- the penalty
@pytest.mark.parametrize(("name", "options"), PENALTIES)
def test_penalty_is_exactly_zero_at_the_single_anchor(name: str, options: dict[str, Any]
                                                      ) -> None:
    agent = make_agent(get(name).build(options))
    agent.begin_task(0)
    assert agent.method.loss_terms(agent.actor, None, agent.context) == {}  # type: ignore[arg-type]
    agent.end_task(0)
    assert penalty(agent).item() == 0.0
    jitter(agent)
    assert penalty(agent).item() > 0.0


def test_l2_penalty_is_the_sum_over_every_anchor() -> None:
    agent = make_agent(L2(L2Config(reg_coef=3.0)))
    finish_tasks(agent, range(3))
    method: L2 = agent.method  # type: ignore[assignment]
    assert len(method.anchors) == 3
    assert penalty(agent).item() == pytest.approx(direct_penalty(agent, 3.0, method.anchors,
                                                                 None), rel=1e-6)


def test_offline_ewc_penalty_is_the_fisher_weighted_sum_over_every_task() -> None:
    agent = make_agent(EWC(EWCConfig(reg_coef=3.0, fisher_samples=64)))
    finish_tasks(agent, range(3))
    method: EWC = agent.method  # type: ignore[assignment]
    assert len(method.fishers) == 3
    assert not torch.equal(method.fishers[0][0], method.fishers[1][0])
    expected = direct_penalty(agent, 3.0, method.anchors, method.fishers)
    assert penalty(agent).item() == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize(("name", "options"), PENALTIES)
def test_penalty_gradient_matches_finite_differences(name: str, options: dict[str, Any]) -> None:
    agent = make_agent(get(name).build(options), dtype=torch.float64)
    finish_tasks(agent, range(2))
    params = trunk(agent)
    analytic = torch.autograd.grad(penalty(agent), params)
    h = 1e-4  # the penalty is quadratic: central differences are exact but for rounding
    for p, grad in zip(params, analytic, strict=True):
        assert p.dtype == torch.float64
        numeric = torch.empty_like(p)
        flat = p.data.view(-1)
        for j in range(flat.numel()):
            keep = flat[j].item()
            flat[j] = keep + h
            up = penalty(agent).item()
            flat[j] = keep - h
            down = penalty(agent).item()
            flat[j] = keep
            numeric.view(-1)[j] = (up - down) / (2 * h)
        torch.testing.assert_close(grad, numeric, rtol=1e-6, atol=1e-8)


# --------------------------------------------------------------------------- the Fisher
def test_fisher_of_a_linear_gaussian_policy_matches_its_closed_form() -> None:
    """One bias-free layer z = Wx, h = relu(z); μ = Ah + b, log σ = Bh + c. Then per sample
    ∂μ_a/∂W_oi = A_ao 1[z_o > 0] x_i and ∂log σ_a/∂W_oi = B_ao 1[z_o > 0] x_i, so
    f_oi = Σ_a (A_ao²/(σ_a² + ε) + 2 B_ao² σ_a²/(σ_a² + ε)) 1[z_o > 0] x_i², clipped at c."""
    torch.manual_seed(0)
    spec = ActorSpec(obs_dim=4, act_dim=3, num_tasks=2, hidden=(), trunk_out=5,
                     log_std_min=-20.0, log_std_max=2.0)
    actor = Actor(spec).double()
    obs = torch.randn(200, 4, dtype=torch.float64)
    (w,) = actor.trunk.parameters()
    head = actor.heads[1]
    a_mat, b_mat = head.weight.detach()[:3], head.weight.detach()[3:]
    z = obs @ w.detach().T
    log_std = z.clamp_min(0) @ b_mat.T + head.bias.detach()[3:]
    assert log_std.abs().max() < 2.0  # not clamped, so its gradient is B's
    var = (2 * log_std).exp()
    for eps, clip in ((0.0, 0.0), (1e-6, 1e-5), (0.5, 0.2)):
        weight = (a_mat.square().T[None] / (var + eps)[:, None, :]
                  + 2 * b_mat.square().T[None] * (var / (var + eps))[:, None, :]).sum(-1)
        per_sample = (weight * (z > 0))[:, :, None] * obs.square()[:, None, :]
        expected = per_sample.clamp_min(clip).mean(0)
        (fisher,) = diagonal_fisher(actor, 1, obs, variance_eps=eps, fisher_min=clip)
        # Actor.head returns fp32 whatever the weights' dtype, hence fp32 tolerances.
        torch.testing.assert_close(fisher, expected, rtol=1e-6, atol=1e-12)


def test_fisher_matches_per_sample_autograd_on_a_deeper_trunk_with_biases() -> None:
    torch.manual_seed(1)
    spec = ActorSpec(obs_dim=4, act_dim=2, num_tasks=2, hidden=(6,), trunk_out=5,
                     log_std_min=-0.02, log_std_max=0.35)
    layers = nn.Sequential(nn.Linear(4, 6), nn.Tanh(), nn.Linear(6, 6, bias=False), nn.ReLU(),
                           nn.Linear(6, 5))
    actor = Actor(spec, trunk=layers).double()
    obs = 2 * torch.randn(70, 4, dtype=torch.float64)  # more than one chunk
    log_std = actor.head(actor.features(obs, 0), 0)[1]
    assert ((log_std == 0.35) | (log_std == -0.02)).any()  # some clamped: zero log σ gradient
    params = list(actor.trunk.parameters())
    eps, clip = 1e-2, 1e-3
    expected = [torch.zeros_like(p) for p in params]
    for x in obs:
        mean, log_std = actor.head(actor.features(x[None], 0), 0)
        var = (2 * log_std.detach()).exp()[0]
        per_sample = [torch.zeros_like(p) for p in params]
        for a in range(2):
            grads_mu = torch.autograd.grad(mean[0, a], params, retain_graph=True)
            grads_ls = torch.autograd.grad(log_std[0, a], params, retain_graph=True,
                                           allow_unused=True, materialize_grads=True)
            for f, gm, gl in zip(per_sample, grads_mu, grads_ls, strict=True):
                f += (gm.square() + 2 * var[a] * gl.square()) / (var[a] + eps)
        for e, f in zip(expected, per_sample, strict=True):
            e += f.clamp_min(clip) / len(obs)
    fisher = diagonal_fisher(actor, 0, obs, variance_eps=eps, fisher_min=clip)
    for f, e in zip(fisher, expected, strict=True):
        torch.testing.assert_close(f, e, rtol=1e-6, atol=1e-12)


def test_fisher_refuses_a_trunk_with_parameters_outside_linear_layers() -> None:
    spec = ActorSpec(obs_dim=4, act_dim=2, num_tasks=1, hidden=(), trunk_out=5,
                     log_std_min=-20.0, log_std_max=2.0)
    actor = Actor(spec, trunk=nn.Sequential(nn.Linear(4, 5), nn.LayerNorm(5)))
    with pytest.raises(TypeError, match=r"nn\.Linear"):
        diagonal_fisher(actor, 0, torch.randn(3, 4))


def test_online_ewc_keeps_one_decayed_fisher_sum_and_the_latest_anchor() -> None:
    """Run online and offline EWC identically: F_online = Σ_k γ^(K−1−k) F_k, θ* = θ*_(K−1)."""
    gamma, lam = 0.5, 3.0
    offline = make_agent(EWC(EWCConfig(reg_coef=lam, fisher_samples=64)))
    online = make_agent(EWC(EWCConfig(reg_coef=lam, fisher_samples=64, online=True,
                                      online_decay=gamma)))
    finish_tasks(offline, range(3))
    finish_tasks(online, range(3))
    off: EWC = offline.method  # type: ignore[assignment]
    on: EWC = online.method  # type: ignore[assignment]
    assert len(on.anchors) == len(on.fishers) == 1 and on.tasks == [0, 1, 2]
    for i in range(len(trunk(online))):
        decayed = gamma**2 * off.fishers[0][i] + gamma * off.fishers[1][i] + off.fishers[2][i]
        torch.testing.assert_close(on.fishers[0][i], decayed, rtol=1e-6, atol=0.0)
        assert torch.equal(on.anchors[0][i], off.anchors[2][i])
    expected = direct_penalty(online, lam, on.anchors, on.fishers)
    assert penalty(online).item() == pytest.approx(expected, rel=1e-6)


# --------------------------------------------------------------------------- memory
def test_memory_is_reported_per_past_task() -> None:
    trunk_bytes = 4 * (OBS * 8 + 8 * 7)
    l2 = make_agent(L2(L2Config()))
    offline = make_agent(EWC(EWCConfig(fisher_samples=16)))
    online = make_agent(EWC(EWCConfig(fisher_samples=16, online=True)))
    for agent in (l2, offline, online):
        finish_tasks(agent, range(2))
    assert l2.method.memory_bytes() == {0: trunk_bytes, 1: trunk_bytes}
    assert offline.method.memory_bytes() == {0: 2 * trunk_bytes, 1: 2 * trunk_bytes}
    assert online.method.memory_bytes() == {0: 0, 1: 2 * trunk_bytes}


@pytest.mark.parametrize(("name", "fits", "too_small"), [
    ("l2", 4 * 104 * 4 / 2**20, 4 * 104 * 4 / 2**20 * 0.99),  # 3 anchors + their mean
    ("ewc", 4 * 104 * 8 / 2**20, 4 * 104 * 8 / 2**20 * 0.99),  # 3 (anchor, Fisher) + 2
])
def test_a_cap_too_small_for_every_task_fails_before_training(name: str, fits: float,
                                                             too_small: float) -> None:
    agent = make_agent(get(name).build({"memory_cap_mb": fits}))
    agent.begin_task(0)
    agent = make_agent(get(name).build({"memory_cap_mb": too_small}))
    with pytest.raises(ValueError, match=f"{name}: memory_cap_mb={too_small}"):
        agent.begin_task(0)


def test_invalid_options_are_refused() -> None:
    with pytest.raises(ValueError, match="reg_coef"):
        L2Config(reg_coef=-1.0)
    with pytest.raises(ValueError, match="online_decay"):
        EWCConfig(online_decay=1.5)
    with pytest.raises(ValueError, match="memory_cap_mb"):
        EWCConfig(memory_cap_mb=0)


# --------------------------------------------------------------------------- end to end
@pytest.mark.parametrize(("name", "options"), [
    ("l2", {}), ("ewc", {"fisher_samples": 256}),
])
def test_a_restored_method_rebuilds_the_same_penalty(name: str, options: dict[str, Any],
                                                     tmp_path) -> None:
    """After a two-task run through the production engine (its exact checkpoint resume is
    tested for every method in test_engine.py), the penalty a restored method builds from its
    anchors is the one it had."""
    method = get(name).build(options)
    result = run_lifelong(method)
    assert np.isfinite(result.p).all()
    state = method.state_dict()
    assert state["tasks"] == [0, 1] and len(state["anchors"]) == 2
    torch.save(state, tmp_path / "method.pt")
    fresh = get(name).build(options)
    fresh.load_state_dict(torch.load(tmp_path / "method.pt", weights_only=True))
    actor = Actor(ActorSpec.from_config(21, 9, 2, SEQUENCE))
    torch.testing.assert_close(
        fresh.loss_terms(actor, None, None)[name],  # type: ignore[arg-type]
        method.loss_terms(actor, None, None)[name],  # type: ignore[arg-type]
        rtol=0.0, atol=0.0,
    )
