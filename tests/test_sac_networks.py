"""Actor and critic networks: squashed-Gaussian density, head isolation, fused twin critics."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lrlbench.sac.config import SACConfig
from lrlbench.sac.networks import Actor, ActorSpec, StackedTwinQ, TwinQ, squashed_gaussian

SPEC = ActorSpec(
    obs_dim=5,
    act_dim=3,
    num_tasks=4,
    hidden=(16, 16),
    trunk_out=24,
    log_std_min=-5.0,
    log_std_max=2.0,
)


def test_log_prob_matches_change_of_variables_with_autograd_jacobian() -> None:
    torch.manual_seed(0)
    mean = torch.randn(6, 3, dtype=torch.float64)
    log_std = torch.randn(6, 3, dtype=torch.float64).clamp(-1.5, 1.0)
    noise = torch.randn(6, 3, dtype=torch.float64)
    action, log_prob = squashed_gaussian(mean, log_std, noise)
    for i in range(6):
        u = mean[i] + log_std[i].exp() * noise[i]
        jacobian = torch.autograd.functional.jacobian(torch.tanh, u)
        base = torch.distributions.Normal(mean[i], log_std[i].exp()).log_prob(u).sum()
        expected = base - torch.linalg.slogdet(jacobian).logabsdet
        torch.testing.assert_close(log_prob[i], expected, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(action[i], torch.tanh(u))


@pytest.mark.parametrize(("mu", "sigma"), [(0.3, 0.5), (-1.0, 1.2), (0.0, 0.05)])
def test_density_integrates_to_one_over_the_action_interval(mu: float, sigma: float) -> None:
    # Integrate exp(log p(a)) over a in (-1, 1) by the midpoint rule in float64.
    n = 400_000
    a = (torch.arange(n, dtype=torch.float64) + 0.5) / n * 2.0 - 1.0
    u = torch.atanh(a)
    mean = torch.full((n, 1), mu, dtype=torch.float64)
    log_std = torch.full((n, 1), math.log(sigma), dtype=torch.float64)
    action, log_prob = squashed_gaussian(mean, log_std, ((u - mu) / sigma)[:, None])
    torch.testing.assert_close(action[:, 0], a)
    integral = (log_prob.exp() * (2.0 / n)).sum().item()
    assert integral == pytest.approx(1.0, abs=2e-4)


def test_log_prob_stays_finite_where_tanh_saturates() -> None:
    mean = torch.tensor([[30.0, -30.0, 0.0]])
    log_std = torch.zeros(1, 3)
    noise = torch.zeros(1, 3)
    action, log_prob = squashed_gaussian(mean, log_std, noise)
    assert torch.equal(action.abs()[0, :2], torch.ones(2))  # tanh rounds to exactly +-1
    assert torch.isfinite(log_prob).all()
    # log(1 - tanh(u)^2) ~ log 4 - 2|u| for large |u|.
    expected = 3 * -0.5 * math.log(2 * math.pi) - 2 * (math.log(4) - 60.0)
    assert log_prob.item() == pytest.approx(expected, rel=1e-6)


def test_log_std_is_clamped_to_the_spec_bounds() -> None:
    actor = Actor(SPEC)
    with torch.no_grad():
        actor.heads[0].weight.zero_()
        actor.heads[0].bias.copy_(torch.tensor([0.0, 0.0, 0.0, 50.0, -50.0, 1.0]))
    _, log_std = actor.head(torch.randn(2, SPEC.trunk_out), 0)
    assert log_std[0].tolist() == [SPEC.log_std_max, SPEC.log_std_min, 1.0]


def test_trunk_is_bias_free_and_heads_are_affine() -> None:
    actor = Actor(ActorSpec.from_config(21, 9, 10, SACConfig()))
    linears = [m for m in actor.trunk if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(21, 256), (256, 256), (256, 512)]
    assert all(m.bias is None for m in linears)
    assert len(actor.heads) == 10
    assert all(h.bias is not None and h.weight.shape == (18, 512) for h in actor.heads)


def test_a_task_pass_leaves_other_heads_without_gradients() -> None:
    actor = Actor(SPEC)
    generator = torch.Generator().manual_seed(0)
    action, log_prob = actor.sample(torch.randn(8, SPEC.obs_dim), 2, generator)
    (action.sum() + log_prob.sum()).backward()
    for task, head in enumerate(actor.heads):
        if task == 2:
            assert head.weight.grad is not None and head.weight.grad.abs().sum() > 0
        else:
            assert head.weight.grad is None and head.bias.grad is None
    assert all(p.grad is not None for p in actor.trunk.parameters())


def test_sampling_noise_comes_from_the_given_generator_only() -> None:
    actor = Actor(SPEC)
    obs = torch.randn(4, SPEC.obs_dim)
    global_state = torch.get_rng_state()
    a1, _ = actor.sample(obs, 0, torch.Generator().manual_seed(7))
    a2, _ = actor.sample(obs, 0, torch.Generator().manual_seed(7))
    a3, _ = actor.sample(obs, 0, torch.Generator().manual_seed(8))
    assert torch.equal(a1, a2) and not torch.equal(a1, a3)
    assert torch.equal(torch.get_rng_state(), global_state)


def test_actor_accepts_a_custom_trunk() -> None:
    trunk = nn.Sequential(nn.Linear(SPEC.obs_dim, SPEC.trunk_out), nn.Tanh())
    actor = Actor(SPEC, trunk=trunk)
    assert actor.trunk is trunk
    action = actor.deterministic(torch.randn(3, SPEC.obs_dim), 1)
    assert action.shape == (3, SPEC.act_dim) and action.abs().max() < 1


def reference_twin_q(twin: TwinQ, obs: Tensor, act: Tensor) -> Tensor:
    """The same two MLPs evaluated one at a time with plain matmuls (autograd throughout)."""
    outs = []
    for k in range(2):
        x = torch.cat((obs, act), dim=-1)
        layers = list(zip(twin.weights, twin.biases, strict=True))
        for i, (w, b) in enumerate(layers):
            x = x @ w[k] + b[k, 0]
            if i < len(layers) - 1:
                x = F.relu(x)
        outs.append(x[:, 0])
    return torch.stack(outs)


def test_fused_twin_q_and_its_gradients_equal_two_separate_mlps() -> None:
    twin = TwinQ(5, 3, (16, 12))
    obs = torch.randn(7, 5, requires_grad=True)
    act = torch.randn(7, 3, requires_grad=True)
    weight = torch.randn(2, 7)  # a generic upstream gradient
    grads = []
    for forward in (twin, lambda o, a: reference_twin_q(twin, o, a)):
        out = forward(obs, act)
        assert out.shape == (2, 7)
        inputs = [obs, act, *twin.parameters()]
        grads.append((out, torch.autograd.grad((out * weight).sum(), inputs)))
    (fused, fused_grads), (ref, ref_grads) = grads
    torch.testing.assert_close(fused, ref)
    for g_fused, g_ref in zip(fused_grads, ref_grads, strict=True):
        torch.testing.assert_close(g_fused, g_ref)


def test_twin_readout_passes_gradcheck_in_float64() -> None:
    twin = TwinQ(4, 2, (6,)).double()
    obs = torch.randn(5, 4, dtype=torch.float64, requires_grad=True)
    act = torch.randn(5, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda o, a: twin(o, a), (obs, act))


def test_twin_q_detached_params_pass_gradient_to_the_action_only() -> None:
    twin = TwinQ(5, 3, (16, 16))
    act = torch.randn(4, 3, requires_grad=True)
    twin(torch.randn(4, 5), act, detach_params=True).sum().backward()
    assert act.grad is not None and act.grad.abs().sum() > 0
    assert all(p.grad is None for p in twin.parameters())
    twin(torch.randn(4, 5), act).sum().backward()
    assert all(p.grad is not None for p in twin.parameters())


def test_twin_q_init_matches_nn_linear_bounds() -> None:
    twin = TwinQ(21, 9, (256, 256))
    for w, b in zip(twin.weights, twin.biases, strict=True):
        bound = 1 / math.sqrt(w.shape[1])
        assert w.abs().max() <= bound and b.abs().max() <= bound
        assert w.std() > 0.5 * bound / math.sqrt(3)  # uniform, not a degenerate fill
        assert not torch.equal(w[0], w[1])  # the twins start different


def test_twin_q_under_bf16_autocast_returns_fp32_close_to_fp32() -> None:
    twin = TwinQ(21, 9, (256, 256))
    obs, act = torch.randn(64, 21), torch.rand(64, 9) * 2 - 1
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = twin(obs, act)
    assert low.dtype == torch.float32
    torch.testing.assert_close(low, twin(obs, act), rtol=0.05, atol=0.02)


class TaskScaledActor(Actor):
    """Task-dependent features, without a batched override: exercises the per-task fallback."""

    def features(self, obs: Tensor, task: int) -> Tensor:
        return (task + 1.0) * self.trunk(obs)


@pytest.mark.parametrize("cls", [Actor, TaskScaledActor])
def test_stacked_features_and_heads_equal_each_tasks_own_pass(cls: type[Actor]) -> None:
    torch.manual_seed(0)
    actor = cls(SPEC)
    tasks = [2, 0, 3]
    obs = torch.randn(3, 7, SPEC.obs_dim)
    mean, log_std = actor.stacked_head(actor.stacked_features(obs, tasks), tasks)
    for row, task in enumerate(tasks):
        own_mean, own_log_std = actor.head(actor.features(obs[row], task), task)
        torch.testing.assert_close(mean[row], own_mean, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(log_std[row], own_log_std, rtol=1e-5, atol=1e-6)


def test_stacked_twin_q_is_each_critics_own_min_q_and_a_frozen_copy() -> None:
    torch.manual_seed(0)
    critics = [TwinQ(5, 3, (16, 8)) for _ in range(3)]
    obs, action = torch.randn(3, 7, 5), torch.rand(3, 7, 3) * 2 - 1
    stacked = StackedTwinQ(critics)
    min_q = stacked.min_q(obs, action)
    for k, critic in enumerate(critics):
        q = critic(obs[k], action[k])
        torch.testing.assert_close(min_q[k], torch.minimum(q[0], q[1]), rtol=1e-5, atol=1e-6)
    assert not any(w.requires_grad for w in stacked.weights + stacked.biases)
    with torch.no_grad():
        critics[0].weights[0].add_(1.0)
    assert torch.equal(stacked.min_q(obs, action), min_q)  # a snapshot, not a view
