"""MAS, PackNet and ClonEx-SAC: each one's defining property, a two-task engine run, exact state
round trips, the registry, bad options; and the SAC ablation options of Continual World."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import SEQUENCE, SUITE, assert_same, run_lifelong
from torch import Tensor

from lrlbench.envs import FlatEnv
from lrlbench.methods.clonex import ClonEx, ClonExConfig, gaussian_kl
from lrlbench.methods.mas import MAS, MASConfig, mas_importance
from lrlbench.methods.packnet import FREE, PackNet, PackNetConfig
from lrlbench.methods.registry import UnknownMethodError, available, get
from lrlbench.runner.engine import task_envs
from lrlbench.runner.loop import train_tasks
from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig
from lrlbench.sac.networks import Actor, ActorSpec

OBS, ACT, TASKS = 5, 2, 3
TINY = SACConfig(actor_hidden=(4,), trunk_out=3, critic_hidden=(8,), batch_size=8,
                 buffer_capacity=200, random_steps=0, learning_starts=8)


def tiny_agent(method: object, config: SACConfig = TINY) -> SACAgent:
    """An agent whose buffers hold 50 random transitions per task."""
    agent = SACAgent(OBS, ACT, TASKS, config, seed=0, method=method)  # type: ignore[arg-type]
    rng = np.random.default_rng(0)
    for buffer in agent.buffers:
        for _ in range(50):
            buffer.add(rng.uniform(-1, 1, OBS), rng.uniform(-1, 1, ACT), rng.standard_normal(),
                       rng.uniform(-1, 1, OBS), False)
    return agent


# ----------------------------------------------------------------------------- MAS
def test_mas_importance_matches_finite_differences_of_the_output_norm() -> None:
    torch.manual_seed(0)
    actor = Actor(ActorSpec(OBS, ACT, 2, (4,), 3, -20.0, 2.0)).double()
    obs = torch.randn(6, OBS, dtype=torch.float64)
    got = mas_importance(actor, 1, obs)

    def norm2(x: Tensor) -> float:
        # ‖(μ, log σ)‖² in float64 (``head`` returns fp32; the clamp is inactive here).
        with torch.no_grad():
            return float(actor.heads[1](actor.trunk(x)).square().sum())

    h = 1e-6
    for param, imp in zip(actor.trunk.parameters(), got, strict=True):
        want = torch.zeros_like(param)
        for i in range(param.numel()):
            flat = param.data.view(-1)
            for x in obs:
                flat[i] += h
                up = norm2(x)
                flat[i] -= 2 * h
                down = norm2(x)
                flat[i] += h
                want.view(-1)[i] += abs(up - down) / (2 * h) / len(obs)
        torch.testing.assert_close(imp, want, rtol=1e-5, atol=1e-8)


def test_mas_accumulates_importance_and_pulls_towards_the_latest_anchor() -> None:
    agent = tiny_agent(MAS(MASConfig(reg_coef=3.0, importance_samples=40)))
    method: MAS = agent.method  # type: ignore[assignment]
    omegas = []
    for task in (0, 1):
        agent.begin_task(task)
        with torch.no_grad():
            for p in agent.actor.trunk.parameters():
                p.add_(0.1)
        state = agent.generator.get_state()
        obs = agent.buffers[task].sample(40, agent.generator).obs
        omegas.append(mas_importance(agent.actor, task, obs))
        agent.generator.set_state(state)
        agent.end_task(task)
    with torch.no_grad():
        for p in agent.actor.trunk.parameters():
            p.add_(0.2)
    term = method.loss_terms(agent.actor, None, agent.context)["mas"]  # type: ignore[arg-type]
    want = sum(float(((a + b) * (p.detach() - c).square()).sum())
               for p, a, b, c in zip(agent.actor.trunk.parameters(), *omegas, method.anchor,
                                     strict=True))
    assert term.item() == pytest.approx(0.5 * 3.0 * want, rel=1e-5)


# ----------------------------------------------------------------------------- PackNet
@pytest.fixture(scope="module")
def packnet_tasks() -> tuple[SACAgent, list[list[Tensor]], list[list[Tensor]]]:
    """Three short tasks through the real training loop; the trunk and owner maps after each."""
    config = SACConfig(random_steps=40, learning_starts=32, batch_size=16, buffer_capacity=200,
                       actor_hidden=(16,), trunk_out=12, critic_hidden=(16,))
    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, 3, config, seed=0,
                     method=PackNet(PackNetConfig(retrain_fraction=0.5)))
    envs = task_envs(("T0", "T3", "T5"), SUITE, seed=0)
    weights, owners = [], []
    for task in range(3):
        train_tasks(agent, [envs[task].train], [task], 80)
        weights.append([m.weight.detach().clone() for m in agent.actor.linears])
        owners.append([o.clone() for o in agent.actor.owners])
    return agent, weights, owners


def test_packnet_weights_of_finished_tasks_are_bitwise_unchanged(packnet_tasks) -> None:
    _, weights, owners = packnet_tasks
    for k in range(1, 3):
        for before, after, owner in zip(weights[k - 1], weights[k], owners[k], strict=True):
            kept = owner < k
            assert kept.any()
            assert torch.equal(before[kept], after[kept])


def test_packnet_masks_are_disjoint_and_split_the_free_weights_evenly(packnet_tasks) -> None:
    agent, _, owners = packnet_tasks
    for owner, layer in zip(owners[-1], agent.actor.linears, strict=True):
        masks = [owner == t for t in range(3)]
        assert not (masks[0] & masks[1]).any() and not (masks[1] & masks[2]).any()
        # ⌈n/3⌉, then ⌈rest/2⌉, then the rest: every weight ends owned.
        n = layer.weight.numel()
        first = -(-n // 3)
        assert int(masks[0].sum()) == first and int(masks[1].sum()) == -(-(n - first) // 2)
        assert not (owner == FREE).any()
    # Owners never change once set.
    for k in range(1, 3):
        for before, after in zip(owners[k - 1], owners[k], strict=True):
            assert torch.equal(before[before != FREE], after[before != FREE])


def test_packnet_evaluates_each_task_with_exactly_its_weights(packnet_tasks) -> None:
    agent, _, _ = packnet_tasks
    actor = agent.actor
    obs = torch.randn(7, FlatEnv.observation_dim, generator=torch.Generator().manual_seed(1))
    for task in range(3):
        x = obs
        for layer, owner in zip(actor.linears, actor.owners, strict=True):
            x = torch.relu(x @ (layer.weight * (owner <= task)).T)
        want = torch.tanh(actor.head(x, task)[0])
        assert torch.equal(actor.deterministic(obs, task), want)
    # A weight of a later task does not reach task 0's output.
    with torch.no_grad():
        before = actor.deterministic(obs, 0)
        actor.linears[0].weight[actor.owners[0] == 2] += 1.0
        assert torch.equal(actor.deterministic(obs, 0), before)
        actor.linears[0].weight[actor.owners[0] == 2] -= 1.0


# ----------------------------------------------------------------------------- ClonEx
def test_gaussian_kl_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    m1, s1, m2, s2 = (torch.randn(4, 3, generator=g, dtype=torch.float64) for _ in range(4))
    want = torch.distributions.kl_divergence(torch.distributions.Normal(m1, s1.exp()),
                                             torch.distributions.Normal(m2, s2.exp())).sum(-1)
    torch.testing.assert_close(gaussian_kl(m1, s1, m2, s2), want)


def test_clonex_cloning_loss_is_zero_at_the_stored_policy_and_positive_after_drift() -> None:
    agent = tiny_agent(ClonEx(ClonExConfig(memory_per_task=30, bc_batch_size=16)))
    agent.begin_task(0)
    agent.end_task(0)
    agent.begin_task(1)
    terms = agent.method.loss_terms(agent.actor, None, agent.context)  # type: ignore[arg-type]
    assert terms["clonex"].item() == pytest.approx(0.0, abs=1e-6)
    with torch.no_grad():
        agent.actor.heads[0].bias.add_(0.5)
    terms = agent.method.loss_terms(agent.actor, None, agent.context)  # type: ignore[arg-type]
    assert terms["clonex"].item() > 0.1
    terms["clonex"].backward()
    assert agent.actor.heads[0].bias.grad is not None and agent.actor.heads[1].bias.grad is None


def test_clonex_probes_each_past_head_then_explores_with_the_best() -> None:
    config = SACConfig(actor_hidden=(4,), trunk_out=3, critic_hidden=(8,), batch_size=8,
                       buffer_capacity=200, random_steps=100, learning_starts=8)
    method = ClonEx(ClonExConfig(memory_per_task=10, probe_steps=20))
    agent = SACAgent(OBS, ACT, TASKS, config, seed=0, method=method)
    method.rows = {0: torch.zeros(1, OBS + 2 * ACT), 1: torch.zeros(1, OBS + 2 * ACT)}
    agent.begin_task(2)
    chosen = []
    for step in range(60):
        chosen.append(method.exploration_task(agent.context))
        reward = 1.0 if 20 <= step < 40 else 0.0  # head 1's window earns the most
        agent.observe(2, np.zeros(OBS), np.zeros(ACT, np.float32), reward, np.zeros(OBS), False)
    assert chosen == [0] * 20 + [1] * 20 + [1] * 20
    assert method.best == {2: 1}
    assert ClonEx(ClonExConfig(exploration=False)).exploration_task(agent.context) is None


# ----------------------------------------------------------------------------- all three
NEW = ["mas", "packnet", "clonex"]


@pytest.mark.parametrize("name, category", [("mas", "regularisation"),
                                            ("packnet", "expansion"), ("clonex", "memory")])
def test_the_registry_lists_each_new_method_in_its_category(name: str, category: str) -> None:
    assert name in available() and get(name).category == category


@pytest.mark.parametrize("name", NEW)
def test_a_two_task_run_and_an_exact_state_round_trip(name: str) -> None:
    run = run_lifelong(get(name).build(), steps=120)
    assert run.p.shape == (2, 2) and np.isfinite(run.p).all()
    state = run.agent.state_dict()
    fresh = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, 2, SEQUENCE, seed=5,
                     method=get(name).build())
    fresh.load_state_dict(state)
    assert_same(fresh.state_dict(), state)
    assert run.agent.method.memory_bytes()


@pytest.mark.parametrize("name, options, word", [
    ("mas", {"reg_coef": -1.0}, "reg_coef"), ("mas", {"importance_samples": 1.5},
                                               "importance_samples"),
    ("packnet", {"retrain_fraction": 2.0}, "retrain_fraction"),
    ("packnet", {"retrain_fraction": True}, "retrain_fraction"),
    ("clonex", {"exploration": 1}, "exploration"), ("clonex", {"probe_steps": 0}, "probe_steps"),
    ("clonex", {"bc_coef": "1"}, "bc_coef"), ("clonex", {"nope": 1}, "nope"),
])
def test_bad_options_raise_a_value_error_naming_them(name: str, options: dict,
                                                     word: str) -> None:
    with pytest.raises(ValueError, match=word):
        get(name).config(options)
    assert issubclass(UnknownMethodError, ValueError)


# ----------------------------------------------------------------------------- SAC ablations
def test_ablation_options_are_stored_only_when_set_and_checked() -> None:
    assert not {"single_head", "reset_optimizer", "critic_regularisation"} & set(
        SACConfig().to_dict())
    on = SACConfig(single_head=True, reset_optimizer=True)
    assert on.to_dict()["single_head"] is True and SACConfig.from_dict(on.to_dict()) == on
    for field, value in (("single_head", 1), ("reset_optimizer", "yes"),
                         ("critic_regularisation", True)):
        with pytest.raises(ValueError, match=field):
            SACConfig(**{field: value})


def test_single_head_shares_one_head_and_reset_optimizer_starts_a_fresh_adam() -> None:
    config = SACConfig(actor_hidden=(4,), trunk_out=3, critic_hidden=(8,), batch_size=8,
                       buffer_capacity=200, random_steps=0, learning_starts=8, single_head=True,
                       reset_optimizer=True)
    agent = tiny_agent(None, config)
    assert agent.actor.heads[0] is agent.actor.heads[2]
    assert len(list(agent.actor.parameters())) == 2 + 2  # two trunk layers, one head (W, b)
    agent.begin_task(0)
    agent.update(0)
    first = agent.actor_optimizer
    assert first.state
    agent.begin_task(0)  # the same task again: kept
    assert agent.actor_optimizer is first
    agent.begin_task(1)
    assert agent.actor_optimizer is not first and not agent.actor_optimizer.state


def test_gem_refuses_a_shared_head() -> None:
    config = SACConfig(actor_hidden=(4,), trunk_out=3, critic_hidden=(8,), single_head=True)
    agent = tiny_agent(get("gem").build(), config)
    with pytest.raises(ValueError, match="single_head"):
        agent.begin_task(0)


# ----------------------------------------------------------------------------- authors' variants
@pytest.mark.parametrize("name, options", [
    ("gem", {"memory_strength": 0.0, "reference": "buffer", "memory_batch_size": 16,
             "reference_entropy": False, "trunk_only": True}),
    ("agem", {"reference": "buffer", "rows_per_task": 16, "reference_entropy": False,
              "trunk_only": True}),
])
def test_the_authors_gem_and_agem_leave_past_heads_alone(name: str, options: dict) -> None:
    agent = tiny_agent(get(name).build(options))
    agent.begin_task(0)
    agent.end_task(0)
    agent.begin_task(1)
    # They read the full past buffers: no episodic memory is kept, or counted as memory.
    assert agent.method.memory_bytes() == {}
    assert agent.method.past_tasks(agent.context) == [0]  # type: ignore[attr-defined]
    for _ in range(5):
        agent.update(1)
        assert agent.actor.heads[0].weight.grad is None


def test_the_actor_loss_without_entropy_is_minus_min_q() -> None:
    agent = tiny_agent(None)
    batch = agent.buffers[0].sample(8, agent.generator)
    state = agent.generator.get_state()
    loss = agent.actor_loss(0, batch, entropy=False)
    agent.generator.set_state(state)
    action, _ = agent.actor.sample(batch.obs, 0, agent.generator)
    q = agent.critics[0](batch.obs, action)
    assert torch.equal(loss, -torch.minimum(q[0], q[1]).mean())
    with pytest.raises(ValueError, match="reference"):
        get("gem").config({"reference": "buffers"})
