"""ER and CLOS: replay only from past memories, the batched replay loss against per-task losses,
CLOS's subspaces, gradients and Stiefel trunk, caps, real sequences and exact checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import run_lifelong
from torch import Tensor, nn

from lrlbench.methods.clos import SubspaceActor, cayley_retraction
from lrlbench.methods.common import MIB
from lrlbench.methods.er import ExperienceReplay
from lrlbench.methods.registry import get
from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig
from lrlbench.sac.networks import ActorSpec, squashed_gaussian

OBS, ACT, TASKS = 6, 3, 3
TINY = SACConfig(actor_hidden=(16, 16), trunk_out=24, critic_hidden=(16,), batch_size=16,
                 buffer_capacity=300, random_steps=0, learning_starts=16, alpha_mode="auto")



def fill(agent: SACAgent, task: int, n: int = 200, marker: float | None = None) -> None:
    """``n`` random transitions in ``task``'s buffer; with ``marker``, obs[:, 0] = marker and
    obs[:, 1] = the row's index, so a replayed row names its task and its row."""
    rng = np.random.default_rng(task)
    obs = rng.uniform(-1, 1, (n, OBS))
    if marker is not None:
        obs[:, 0], obs[:, 1] = marker, np.arange(n)
    fields = (obs, rng.uniform(-1, 1, (n, ACT)), rng.standard_normal(n),
              rng.uniform(-1, 1, (n, OBS)), np.zeros(n))
    for row in zip(*fields, strict=True):
        agent.buffers[task].add(*row)


def train(agent: SACAgent, task: int, updates: int) -> list[dict[str, float]]:
    agent.begin_task(task)
    metrics = [agent.update(task) for _ in range(updates)]
    agent.end_task(task)
    return metrics


# ----------------------------------------------------------------------------- ER
def test_er_replays_only_past_tasks_memories_and_nothing_in_the_first_task():
    method = ExperienceReplay(get("er").config_cls(memory_per_task=50, replay_batch_size=12))
    agent = SACAgent(OBS, ACT, TASKS, TINY, seed=0, method=method)
    seen: list[Tensor] = []
    replaying = False
    agent.actor.trunk.register_forward_hook(
        lambda _m, args, _out: seen.append(args[0].detach().clone()) if replaying else None
    )
    original = method.replay_loss

    def spy(*args, **kwargs):
        nonlocal replaying
        replaying = True
        try:
            return original(*args, **kwargs)
        finally:
            replaying = False

    method.replay_loss = spy  # type: ignore[method-assign]
    for task in range(TASKS):
        fill(agent, task, marker=10.0 * (task + 1))
    first = train(agent, 0, 5)
    assert seen == [] and all("er" not in m for m in first)
    memory_ids = {0: set(method.memory.whole(0).obs[:, 1].tolist())}
    assert len(memory_ids[0]) == 50
    # Overwrite task 0's buffer: replay must come from its memory, not from the buffer.
    agent.buffers[0].data[:, 0] = -99.0
    train(agent, 1, 3)
    memory_ids[1] = set(method.memory.whole(1).obs[:, 1].tolist())
    seen.clear()
    agent.begin_task(2)
    metrics = [agent.update(2) for _ in range(4)]
    assert all("er" in m and np.isfinite(m["er"]) for m in metrics)
    assert len(seen) == 4
    for rows in seen:
        assert rows.shape[0] == 12  # 6 per past task
        markers = rows[:, 0].tolist()
        assert markers == [10.0] * 6 + [20.0] * 6
        for task, block in ((0, rows[:6]), (1, rows[6:])):
            assert set(block[:, 1].tolist()) <= memory_ids[task]


@pytest.mark.parametrize("name", ["er", "clos"])
def test_batched_replay_loss_is_the_mean_of_each_past_tasks_own_actor_loss(name):
    """One trunk pass, stacked heads and stacked critics give each task's own SAC actor loss
    (own head, own critic, own temperature, CLOS's own projection), for the same noise."""
    method = get(name).build({"memory_per_task": 40})
    agent = SACAgent(OBS, ACT, TASKS, TINY, seed=1, method=method)
    for task in range(TASKS):
        fill(agent, task)
    for task in range(2):
        train(agent, task, 3)
    with torch.no_grad():
        agent.log_alpha[0].fill_(-1.0)
        agent.log_alpha[1].fill_(0.5)
    agent.begin_task(2)
    past = method.past_tasks(agent.context)  # type: ignore[attr-defined]
    assert past == [0, 1]
    obs = method.memory.stacked(past).sample(5, agent.generator)  # type: ignore[attr-defined]
    noise = torch.randn(2, 5, ACT, generator=torch.Generator().manual_seed(0))
    batched = agent.past_actor_loss(past, obs, noise)
    per_task = []
    for k in range(2):
        mean, log_std = agent.actor.head(agent.actor.features(obs[k], k), k)
        action, log_prob = squashed_gaussian(mean, log_std, noise[k])
        q = agent.critics[k](obs[k], action)
        alpha = agent.log_alpha[k].exp()
        per_task.append((alpha * log_prob - torch.minimum(q[0], q[1])).mean())
    reference = torch.stack(per_task).mean()
    torch.testing.assert_close(batched, reference, rtol=1e-5, atol=1e-5)
    grads = torch.autograd.grad(batched, list(agent.actor.heads[0].parameters()))
    ref_grads = torch.autograd.grad(reference, list(agent.actor.heads[0].parameters()))
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-6)


def test_er_memory_cap_is_honoured():
    row_bytes = (2 * OBS + ACT + 2) * 4
    cap_mb = 60 * row_bytes / MIB  # room for 60 transitions in all
    method = get("er").build({"memory_per_task": 50, "memory_cap_mb": cap_mb})
    agent = SACAgent(OBS, ACT, TASKS, TINY, seed=0, method=method)
    for task in range(TASKS):
        fill(agent, task)
        train(agent, task, 1)
        assert sum(method.memory_bytes().values()) <= cap_mb * MIB
    assert method.memory_bytes() == {0: 20 * row_bytes, 1: 20 * row_bytes, 2: 20 * row_bytes}


# ----------------------------------------------------------------------------- CLOS
def test_clos_projections_are_mutually_orthogonal_rank_r_projections():
    actor = SubspaceActor(ActorSpec.from_config(OBS, ACT, TASKS, TINY))
    rank = TINY.trunk_out // TASKS
    projections = [u @ u.T for u in actor.bases]
    for i, p_i in enumerate(projections):
        torch.testing.assert_close(p_i @ p_i, p_i, atol=1e-6, rtol=0)
        assert torch.linalg.matrix_rank(p_i) == rank
        for j, p_j in enumerate(projections):
            if i != j:
                torch.testing.assert_close(p_i @ p_j, torch.zeros_like(p_i), atol=1e-6, rtol=0)


def features_gradient(agent: SACAgent, task: int, obs: Tensor) -> Tensor:
    """∂(task's SAC actor loss)/∂φ at the trunk's output φ for ``obs``."""
    captured: list[Tensor] = []

    def keep(_m: nn.Module, _args: tuple[Tensor, ...], out: Tensor) -> None:
        out.retain_grad()
        captured.append(out)

    handle = agent.actor.trunk.register_forward_hook(keep)
    agent.actor_loss(task, agent.buffers[task].sample(1, agent.generator)._replace(obs=obs)
                     ).backward()
    handle.remove()
    grad = captured[0].grad
    assert grad is not None
    return grad


@pytest.mark.parametrize("method_name", ["clos", "sac"])
def test_clos_gradient_into_the_features_stays_in_the_tasks_subspace(method_name):
    """The property CLOS promises: task t's loss moves the trunk output φ only within span(U_t),
    so no other task's projected features P_j φ change to first order and the two tasks'
    gradients at φ are orthogonal. Plain SAC (same heads, no projection) is the control."""
    method = get(method_name).build()
    agent = SACAgent(OBS, ACT, TASKS, TINY, seed=2, method=method)
    for task in range(TASKS):
        fill(agent, task)
    obs = torch.rand(64, OBS) * 2 - 1
    g0, g1 = features_gradient(agent, 0, obs), features_gradient(agent, 1, obs)
    cosine = ((g0 * g1).sum(dim=1) / (g0.norm(dim=1) * g1.norm(dim=1))).abs().max()
    if method_name == "sac":
        assert cosine > 0.1  # without the projections the two tasks' gradients overlap
        return
    assert cosine < 1e-5
    bases = agent.actor.bases  # type: ignore[attr-defined]
    scale = g0.abs().max()
    assert scale > 0
    torch.testing.assert_close(g0 @ bases[0] @ bases[0].T, g0, atol=1e-6 * scale, rtol=0)
    for other in (1, 2):  # P_j g0 = 0: no other task's projected features move
        assert (g0 @ bases[other]).abs().max() <= 1e-6 * scale


def test_cayley_retraction_is_the_exact_cayley_transform_and_stays_orthonormal():
    torch.manual_seed(0)
    for n, p in ((40, 40), (40, 7), (64, 32)):
        x = nn.init.orthogonal_(torch.empty(n, p))
        d = 1e-3 * torch.randn(n, p)  # Adam-sized steps, ‖E‖ ≈ 1e-2
        y = cayley_retraction(x, d)
        # The closed form in float64, with the n × n skew matrix W = A Xᵀ − X Aᵀ.
        x64, d64 = x.double(), d.double()
        a = d64 - 0.5 * x64 @ (x64.T @ d64)
        w = a @ x64.T - x64 @ a.T
        eye = torch.eye(n, dtype=torch.float64)
        exact = torch.linalg.solve(eye - 0.5 * w, (eye + 0.5 * w) @ x64)
        torch.testing.assert_close(y.double(), exact, atol=1e-6, rtol=0)
        torch.testing.assert_close(y.T @ y, torch.eye(p), atol=1e-6, rtol=0)
        # To first order the step is D's tangent part D − X sym(XᵀD).
        k = x.T @ d
        tangent = d - x @ (0.5 * (k + k.T))
        assert (y - x - tangent).abs().max() < 0.05 * tangent.abs().max()


def test_clos_trunk_stays_on_the_stiefel_manifold_over_200_updates():
    """Tall, square and wide layers (obs 6 → 32 → 32 → 16 → 48): after every update, within
    1e-5, XᵀX = I for each tall view X, while the weights really move."""
    config = SACConfig(actor_hidden=(32, 32, 16), trunk_out=48, critic_hidden=(16,),
                       batch_size=16, buffer_capacity=300, random_steps=0, learning_starts=16)
    method = get("clos").build()
    agent = SACAgent(OBS, ACT, TASKS, config, seed=0, method=method)
    fill(agent, 0)
    views = method.actor.stiefel_weights()  # type: ignore[attr-defined]
    assert [tuple(v.shape) for v in views] == [(32, 6), (32, 32), (32, 16), (48, 16)]
    start = [v.detach().clone() for v in views]
    agent.begin_task(0)
    worst = 0.0
    for _ in range(200):
        agent.update(0)
        for v in views:
            gram = v.detach().T @ v.detach()
            worst = max(worst, float((gram - torch.eye(gram.shape[0])).abs().max()))
    assert worst <= 1e-5
    assert all((v.detach() - s).abs().max() > 1e-3 for v, s in zip(views, start, strict=True))


# ----------------------------------------------------------------------------- both
@pytest.mark.parametrize("name", ["er", "clos"])
def test_two_task_sequence_completes_with_finite_returns(suite, name):
    method = get(name).build({"memory_per_task": 100})
    result = run_lifelong(method)
    assert result.p.shape == (2, 2) and np.isfinite(result.p).all()
    row_bytes = (2 * 21 + 9 + 2) * 4
    assert method.memory_bytes() == {0: 100 * row_bytes, 1: 100 * row_bytes}
