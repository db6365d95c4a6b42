"""A-GEM and GEM: the projections against closed forms and an independent solver, the batched
past-task gradients against per-task autograd, memories, checkpoints."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from conftest import run_lifelong
from scipy.optimize import minimize
from torch import Tensor, nn

from lrlbench.methods.agem import AGEM, AGEMConfig
from lrlbench.methods.gem import GEM, GEMConfig, PastGradients, solve_dual
from lrlbench.methods.registry import get
from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig
from lrlbench.sac.hooks import Method
from lrlbench.sac.networks import Actor, ActorSpec, squashed_gaussian

OBS, ACT, TASKS = 6, 3, 3
CURRENT = 2  # tasks 0 and 1 are past
TINY = SACConfig(actor_hidden=(8,), trunk_out=7, critic_hidden=(16,), batch_size=16,
                 buffer_capacity=200, random_steps=0, learning_starts=16)



def make_agent(method: Method, sizes: tuple[int, ...] = (100, 100, 100)) -> SACAgent:
    """A tiny agent with ``sizes[k]`` random transitions in task k's buffer, tasks 0 and 1
    finished (their memories stored) and task 2 begun."""
    agent = SACAgent(OBS, ACT, TASKS, TINY, seed=0, method=method)
    rng = np.random.default_rng(0)
    for buffer, n in zip(agent.buffers, sizes, strict=True):
        fields = (rng.uniform(-1, 1, (n, OBS)), rng.uniform(-1, 1, (n, ACT)),
                  rng.standard_normal(n), rng.uniform(-1, 1, (n, OBS)), np.zeros(n))
        for row in zip(*fields, strict=True):
            buffer.add(*row)
    for task in range(CURRENT):
        agent.begin_task(task)
        agent.end_task(task)
    agent.begin_task(CURRENT)
    return agent


def params_of(agent: SACAgent) -> list[Tensor]:
    return list(agent.actor.parameters())


def full(tensors: list[Tensor | None], like: list[Tensor]) -> Tensor:
    """One float64 vector over the whole actor; None (no gradient) counts as zeros."""
    return torch.cat([(torch.zeros_like(p) if t is None else t).reshape(-1).double()
                      for t, p in zip(tensors, like, strict=True)])


def owned(agent: SACAgent) -> Tensor:
    """True on the entries of the whole-actor vector that the current task's loss reaches:
    the trunk and the current head."""
    mine = {id(p) for p in agent.actor.trunk.parameters()}
    mine |= {id(p) for p in agent.actor.heads[CURRENT].parameters()}
    return torch.cat([torch.full((p.numel(),), id(p) in mine) for p in params_of(agent)])


def set_grads(agent: SACAgent, vector: Tensor) -> None:
    """Write ``vector`` into the trunk's and the current head's ``.grad``; other heads: None
    (as after the actor's backward)."""
    mask = owned(agent)
    offset = 0
    for p in params_of(agent):
        n = p.numel()
        p.grad = vector[offset:offset + n].view_as(p).float().clone() if mask[offset] else None
        offset += n


def primal_projection(g: np.ndarray, constraints: np.ndarray) -> np.ndarray:
    """argmin_x ½‖x − g‖² s.t. constraints @ x ≥ 0, by SLSQP (independent of quadprog)."""
    result = minimize(
        lambda x: 0.5 * np.sum((x - g) ** 2), g, jac=lambda x: x - g, method="SLSQP",
        constraints=[{"type": "ineq", "fun": lambda x: constraints @ x,
                      "jac": lambda x: constraints}],
        options={"ftol": 1e-12, "maxiter": 1000},
    )
    assert result.success, result.message
    return result.x



def own_actor_loss(agent: SACAgent, task: int, obs: Tensor, noise: Tensor) -> Tensor:
    """``task``'s SAC actor loss on ``obs`` with the given policy noise, one task alone."""
    mean, log_std = agent.actor.head(agent.actor.features(obs, task), task)
    action, log_prob = squashed_gaussian(mean, log_std, noise)
    q = agent.critics[task](obs, action)
    return (agent.config.alpha * log_prob - torch.minimum(q[0], q[1])).mean()


# --------------------------------------------------------------------------- A-GEM
def agem_agent() -> tuple[SACAgent, AGEM]:
    method = AGEM(AGEMConfig(memory_per_task=50, ref_batch_size=20))
    return make_agent(method), method


def test_agem_reference_is_the_mean_past_loss_gradient_through_each_past_head() -> None:
    agent, method = agem_agent()
    params, generator = params_of(agent), agent.generator
    state = generator.get_state()
    ref = method.reference_gradient(params, agent.context)
    generator.set_state(state)  # the same rows and policy noise, drawn as the method draws them
    obs = method.memory.stacked(range(CURRENT)).sample(10, generator)
    noise = torch.randn(CURRENT, 10, ACT, generator=generator)
    per_task = [torch.autograd.grad(own_actor_loss(agent, k, obs[k], noise[k]), params,
                                    allow_unused=True) for k in range(CURRENT)]
    expected = (full(list(per_task[0]), params) + full(list(per_task[1]), params)) / 2
    torch.testing.assert_close(full(list(ref), params), expected, rtol=1e-5, atol=1e-8)
    heads = agent.actor.heads
    used = {id(p) for p, r in zip(params, ref, strict=True) if r is not None}
    assert all(id(p) in used for k in range(CURRENT) for p in heads[k].parameters())
    assert not any(id(p) in used for p in heads[CURRENT].parameters())


def test_agem_projects_a_violating_gradient_onto_the_closest_admissible_vector() -> None:
    agent, method = agem_agent()
    params, generator = params_of(agent), agent.generator
    state = generator.get_state()
    ref = full(list(method.reference_gradient(params, agent.context)), params)
    noise = torch.randn(ref.shape, generator=torch.Generator().manual_seed(0), dtype=ref.dtype)
    set_grads(agent, -ref + 0.5 * ref.norm() / noise.norm() * noise)
    g = full([p.grad for p in params], params)
    assert g @ ref < 0
    generator.set_state(state)  # the method redraws the same reference batch and noise
    method.transform_grads(params, agent.context)
    projected = full([p.grad for p in params], params)
    scale = float(ref.norm() * g.norm())
    assert projected @ ref >= -1e-6 * scale
    torch.testing.assert_close(projected, g - (g @ ref) / (ref @ ref) * ref, rtol=1e-5,
                               atol=1e-6 * float(g.abs().max()))
    closest = primal_projection(g.numpy(), ref.numpy()[None])
    np.testing.assert_allclose(projected.numpy(), closest, atol=1e-5 * float(g.abs().max()))
    # The past heads now have a gradient; the current head's is untouched.
    heads = agent.actor.heads
    assert all(p.grad is not None for k in range(CURRENT) for p in heads[k].parameters())
    current = owned(agent) & (torch.arange(len(g)) >= sum(p.numel() for p in
                                                          agent.actor.trunk.parameters()))
    assert torch.equal(projected[current], g[current])


def test_agem_leaves_an_admissible_gradient_untouched() -> None:
    agent, method = agem_agent()
    params, generator = params_of(agent), agent.generator
    state = generator.get_state()
    ref = full(list(method.reference_gradient(params, agent.context)), params)
    set_grads(agent, ref + 0.1 * torch.sin(torch.arange(len(ref), dtype=ref.dtype)))
    before = [None if p.grad is None else p.grad.clone() for p in params]
    assert full(before, params) @ ref > 0
    generator.set_state(state)
    method.transform_grads(params, agent.context)
    for p, b in zip(params, before, strict=True):
        assert (p.grad is None and b is None) or torch.equal(p.grad, b)


# --------------------------------------------------------------------------- GEM
@pytest.mark.parametrize("seed", range(6))
def test_gem_dual_gives_the_primal_projection_and_satisfies_every_constraint(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t, dim = (1, 2, 3, 5, 5, 8)[seed], 40
    g_mat = rng.standard_normal((t, dim))
    g = -0.7 * g_mat.sum(0) + rng.standard_normal(dim)
    assert (g_mat @ g < 0).any()
    gram = torch.from_numpy(g_mat @ g_mat.T)
    gg = torch.from_numpy(g_mat @ g)
    v = solve_dual(gram, gg, margin=0.0, eps=0.0).numpy()
    projected = g + g_mat.T @ v
    assert (g_mat @ projected >= -1e-9).all()
    np.testing.assert_allclose(projected, primal_projection(g, g_mat), atol=1e-5)
    # GEM's margin pushes v up and keeps every constraint: G g̃ = GGᵀv + Gg ≥ 0 at the optimum.
    v = solve_dual(gram, gg, margin=0.5, eps=0.0).numpy()
    assert (v >= 0.5 - 1e-12).all()
    assert (g_mat @ (g + g_mat.T @ v) >= -1e-9).all()


class BiasedTrunkGEM(GEM):
    """GEM on an actor whose trunk has biases and a tanh, to cover those gradients too."""

    def build_actor(self, spec: ActorSpec) -> Actor:
        return Actor(spec, trunk=nn.Sequential(nn.Linear(spec.obs_dim, 8), nn.Tanh(),
                                               nn.Linear(8, spec.trunk_out)))


@pytest.mark.parametrize(("cls", "batch_size"), [(GEM, None), (BiasedTrunkGEM, 12)])
def test_gem_batched_past_gradients_equal_per_task_autograd(cls: type[GEM],
                                                            batch_size: int | None) -> None:
    # Task 0 holds fewer transitions than a memory takes: memories of 30 and 40 rows.
    method = cls(GEMConfig(memory_per_task=40, memory_batch_size=batch_size))
    agent = make_agent(method, sizes=(30, 100, 100))
    assert method.memory_bytes()[0] < method.memory_bytes()[1]
    generator = agent.generator
    state = generator.get_state()
    past = method.past_gradients(agent.context)
    generator.set_state(state)
    trunk = list(agent.actor.trunk.parameters())
    assert past.tasks == [0, 1]
    # Draw as the method does: equal batches go through one batched pass (all rows, then
    # one noise tensor); memories of different sizes one task at a time.
    if batch_size is not None:
        obs = [method.memory.sample(k, batch_size, generator).obs for k in past.tasks]
        noise = torch.randn(len(obs), batch_size, ACT, generator=generator)
    for row, k in enumerate(past.tasks):
        head = list(agent.actor.heads[k].parameters())
        loss = (own_actor_loss(agent, k, obs[row], noise[row]) if batch_size is not None
                else agent.actor_loss(k, method.memory.whole(k)))
        grads = torch.autograd.grad(loss, trunk + head)
        torch.testing.assert_close(past.trunk[row], torch.cat([g.reshape(-1)
                                                               for g in grads[:len(trunk)]]),
                                   rtol=1e-5, atol=1e-7)
        for mine, theirs in zip(past.heads[row], grads[len(trunk):], strict=True):
            torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-7)


def past_matrix(agent: SACAgent, past: PastGradients) -> Tensor:
    """G over the whole actor: task k's trunk row, its own head, zeros elsewhere."""
    params = params_of(agent)
    trunk = list(agent.actor.trunk.parameters())
    trunk_ids = {id(p) for p in trunk}
    rows = []
    for row, k in enumerate(past.tasks):
        trunk_parts = iter(past.trunk[row].split([p.numel() for p in trunk]))
        head_parts = {id(p): g for p, g in zip(agent.actor.heads[k].parameters(),
                                               past.heads[row], strict=True)}
        parts = [next(trunk_parts) if id(p) in trunk_ids else head_parts.get(id(p))
                 for p in params]
        rows.append(full(parts, params))
    return torch.stack(rows)


def test_gem_projection_on_the_actor_matches_the_independent_solver() -> None:
    method = GEM(GEMConfig(memory_per_task=40, memory_strength=0.0, qp_eps=0.0))
    agent = make_agent(method)
    params, generator = params_of(agent), agent.generator
    state = generator.get_state()
    g_mat = past_matrix(agent, method.past_gradients(agent.context))
    noise = torch.randn(g_mat.shape[1], generator=torch.Generator().manual_seed(1),
                        dtype=torch.float64)
    set_grads(agent, -g_mat.sum(0) + 0.3 * g_mat.norm() / noise.norm() * noise)
    g = full([p.grad for p in params], params)
    assert (g_mat @ g < 0).any()
    generator.set_state(state)
    method.transform_grads(params, agent.context)
    projected = full([p.grad for p in params], params)
    scale = float(g_mat.norm(dim=1).max() * g.norm())
    assert (g_mat @ projected >= -1e-6 * scale).all()
    closest = primal_projection(g.numpy(), g_mat.numpy())
    np.testing.assert_allclose(projected.numpy(), closest, atol=1e-5 * float(g.abs().max()))


def test_gem_leaves_an_admissible_gradient_untouched() -> None:
    method = GEM(GEMConfig(memory_per_task=40))
    agent = make_agent(method)
    params, generator = params_of(agent), agent.generator
    state = generator.get_state()
    g_mat = past_matrix(agent, method.past_gradients(agent.context))
    # g = Gᵀ(GGᵀ)⁻¹1 restricted to what the current loss reaches: G g = 1 > 0 for both tasks.
    masked = g_mat * owned(agent)
    g = masked.T @ torch.linalg.solve(masked @ masked.T, torch.ones(len(g_mat),
                                                                    dtype=torch.float64))
    set_grads(agent, g)
    before = [None if p.grad is None else p.grad.clone() for p in params]
    assert (g_mat @ full(before, params) > 0).all()
    generator.set_state(state)
    method.transform_grads(params, agent.context)
    for p, b in zip(params, before, strict=True):
        assert (p.grad is None and b is None) or torch.equal(p.grad, b)


# --------------------------------------------------------------------------- memory
@pytest.mark.parametrize("name", ["agem", "gem"])
def test_memories_are_reported_per_task_and_shrink_under_the_cap(name: str) -> None:
    row = (2 * OBS + ACT + 2) * 4
    method = get(name).build({"memory_per_task": 50})
    make_agent(method)
    assert method.memory_bytes() == {0: 50 * row, 1: 50 * row}
    capped = get(name).build({"memory_per_task": 50, "memory_cap_mb": 61 * row / 2**20})
    make_agent(capped)
    assert capped.memory_bytes() == {0: 30 * row, 1: 30 * row}


def test_invalid_options_are_refused() -> None:
    with pytest.raises(ValueError, match="ref_batch_size"):
        AGEMConfig(ref_batch_size=0)
    with pytest.raises(ValueError, match="memory_strength"):
        GEMConfig(memory_strength=-0.1)


# --------------------------------------------------------------------------- end to end
@pytest.mark.parametrize(("name", "options"), [
    ("agem", {"memory_per_task": 200, "ref_batch_size": 32}),
    ("gem", {"memory_per_task": 64}),
])
def test_a_two_task_run_keeps_a_memory_of_each_task(name: str, options: dict[str, Any]) -> None:
    """Through the production engine (its exact checkpoint resume is tested for every method
    in test_engine.py)."""
    method = get(name).build(options)
    result = run_lifelong(method)
    assert np.isfinite(result.p).all()
    assert method.state_dict()["memory"]["tasks"] == [0, 1]
    assert set(method.memory_bytes()) == {0, 1}
