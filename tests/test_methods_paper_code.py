"""The paper authors' variants (yangfanthu/ll_orthog) of ER, EWC, L2 and CLOS: each option does
what the authors' code does, bad values are refused, and added state round-trips exactly."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from conftest import assert_xavier_uniform
from torch import Tensor, nn

from lrlbench.methods.clos import CLOSConfig, OrthogSubspace, authors_cayley_step
from lrlbench.methods.er import ERConfig, ExperienceReplay
from lrlbench.methods.ewc import EWC, EWCConfig
from lrlbench.methods.l2 import L2, L2Config
from lrlbench.methods.registry import available
from lrlbench.runner.experiment import load_presets
from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig
from lrlbench.sac.hooks import Method, TaskContext

OBS, ACT, TASKS = 6, 3, 3
TINY = SACConfig(actor_hidden=(8,), trunk_out=12, critic_hidden=(16,), batch_size=16,
                 buffer_capacity=200, random_steps=0, learning_starts=16)


def make_agent(method: Method, seed: int = 0) -> SACAgent:
    """A tiny agent whose task buffers hold 100 random transitions each."""
    agent = SACAgent(OBS, ACT, TASKS, TINY, seed=seed, method=method)
    rng = np.random.default_rng(seed)
    for buffer in agent.buffers:
        fields = (rng.uniform(-1, 1, (100, OBS)), rng.uniform(-1, 1, (100, ACT)),
                  rng.standard_normal(100), rng.uniform(-1, 1, (100, OBS)), np.zeros(100))
        for row in zip(*fields, strict=True):
            buffer.add(*row)
    return agent


def run_task(agent: SACAgent, task: int, updates: int) -> list[dict[str, float]]:
    agent.begin_task(task)
    metrics = [agent.update(task) for _ in range(updates)]
    agent.end_task(task)
    return metrics


def first_weight(agent: SACAgent) -> Tensor:
    return next(m for m in agent.actor.trunk if isinstance(m, nn.Linear)).weight


def rng_states(agent: SACAgent) -> tuple[Tensor, dict]:
    return agent.generator.get_state(), copy.deepcopy(agent.np_rng.bit_generator.state)


def set_rng_states(agent: SACAgent, states: tuple[Tensor, dict]) -> None:
    agent.generator.set_state(states[0])
    agent.np_rng.bit_generator.state = copy.deepcopy(states[1])


def test_paper_code_preset_sets_every_authors_variant():
    preset = load_presets()["paper-code"]
    assert preset["er"]["replay"] == preset["clos"]["replay"] == "authors"
    assert preset["ewc"]["penalty"] == preset["l2"]["penalty"] == "authors"
    assert preset["clos"]["variant"] == "authors"
    for name in ("er", "ewc", "l2", "clos"):
        available()[name].config_cls(**preset[name])  # every value is valid


@pytest.mark.parametrize(("config", "option"), [
    (lambda: ERConfig(replay="buffer"), "replay"),
    (lambda: CLOSConfig(replay=1), "replay"),
    (lambda: CLOSConfig(variant="xavier"), "variant"),
    (lambda: EWCConfig(penalty="first_order"), "penalty"),
    (lambda: EWCConfig(penalty="authors", online=True), "online"),
    (lambda: L2Config(penalty=True), "penalty"),
])
def test_bad_variant_values_are_refused_naming_the_option(config, option):
    with pytest.raises(ValueError, match=option):
        config()


# ----------------------------------------------------------------------------- ER
def test_er_authors_draws_one_task_uniformly_from_all_seen_tasks_including_the_current():
    method = ExperienceReplay(ERConfig(replay="authors", replay_batch_size=32))
    agent = make_agent(method)
    agent.begin_task(0)
    assert method.replay_task(agent.context) is None and method.replay_loss(agent.context) is None
    agent.end_task(0)
    for task in (1, 2):
        agent.begin_task(task)
    ctx = agent.context
    draws = np.bincount([method.replay_task(ctx) for _ in range(6000)], minlength=TASKS)
    # Uniform over {0, 1, 2}: each count is 2000 ± 5σ (σ = 36.5).
    assert np.all(np.abs(draws - 2000) < 183), draws


def test_er_authors_replays_minus_min_q_on_the_full_buffer_of_the_drawn_task():
    method = ExperienceReplay(ERConfig(replay="authors", replay_batch_size=32,
                                       memory_per_task=5))
    agent = make_agent(method)
    for task in (0, 1):
        run_task(agent, task, 2)
    assert method.memory_bytes() == {}  # no episodic memory: the full buffers are read
    agent.begin_task(2)
    ctx = agent.context
    for _ in range(5):
        states = rng_states(agent)
        loss = method.replay_loss(ctx)
        set_rng_states(agent, states)
        task = int(agent.np_rng.integers(3))
        rows = agent.buffers[task].sample(32, agent.generator)
        assert len(agent.buffers[task]) == 100 > 5
        with torch.no_grad():
            expected = agent.actor_loss(task, rows, entropy=False)
        assert torch.equal(loss.detach(), expected)


def resume_is_exact(method_factory, tasks_before: int = 1, updates: int = 4) -> None:
    """Train, checkpoint mid-task, continue; a fresh agent from the checkpoint continues
    bitwise identically (metrics and actor)."""
    agent = make_agent(method_factory())
    for task in range(tasks_before):
        run_task(agent, task, updates)
    agent.begin_task(tasks_before)
    for _ in range(updates):
        agent.update(tasks_before)
    saved = copy.deepcopy(agent.state_dict())
    expected = [agent.update(tasks_before) for _ in range(updates)]
    other = make_agent(method_factory(), seed=1)
    other.load_state_dict(saved)
    other.begin_task(tasks_before)
    assert [other.update(tasks_before) for _ in range(updates)] == expected
    for a, b in zip(agent.actor.state_dict().values(), other.actor.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)


def test_er_authors_resumes_exactly():
    resume_is_exact(lambda: ExperienceReplay(ERConfig(replay="authors", replay_batch_size=8)),
                    tasks_before=2)


# ----------------------------------------------------------------------------- EWC / L2
def jitter(agent: SACAgent) -> None:
    with torch.no_grad():
        for p in agent.actor.trunk.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=agent.generator))


def finish(agent: SACAgent, tasks: range) -> None:
    for task in tasks:
        agent.begin_task(task)
        jitter(agent)
        agent.end_task(task)
    jitter(agent)


def only_first_layer_has_grad(agent: SACAgent, term: Tensor) -> Tensor:
    agent.actor.zero_grad(set_to_none=True)
    term.backward()
    weight = first_weight(agent)
    for p in agent.actor.parameters():
        if p is not weight:
            assert p.grad is None or not p.grad.any()
    return weight.grad


def test_ewc_authors_is_the_first_order_term_on_the_first_layer():
    method = EWC(EWCConfig(penalty="authors", reg_coef=0.01))
    agent = make_agent(method)
    finish(agent, range(2))
    agent.begin_task(2)
    assert [len(a) for a in method.anchors] == [1, 1] and method.fishers == []
    weight = first_weight(agent)
    states = rng_states(agent)
    term = method.loss_terms(agent.actor, None, agent.context)["ewc"]
    set_rng_states(agent, states)
    expected, grads = 0.0, 0.0
    for task in (0, 1):  # the authors' ewc.py lines 118-144, by hand
        rows = agent.buffers[task].sample(TINY.batch_size, agent.generator)
        action, _ = agent.actor.sample(rows.obs, task, agent.generator)
        q = agent.critics[task](rows.obs, action)
        (g,) = torch.autograd.grad((-torch.minimum(q[0], q[1])).mean(), weight)
        expected += float((g * (weight.detach() - method.anchors[task][0])).sum())
        grads = grads + g
    assert math.isclose(float(term.detach()), 0.01 * expected, rel_tol=1e-5)
    torch.testing.assert_close(only_first_layer_has_grad(agent, term), 0.01 * grads)
    # Exact round trip of the added state.
    other = EWC(EWCConfig(penalty="authors", reg_coef=0.01))
    other.load_state_dict(copy.deepcopy(method.state_dict()))
    set_rng_states(agent, states)
    again = other.loss_terms(agent.actor, None, agent.context)["ewc"]
    assert torch.equal(again.detach(), term.detach())
    assert other.memory_bytes() == {0: weight.numel() * 4, 1: weight.numel() * 4}


def test_l2_authors_is_the_signed_sum_of_first_layer_differences():
    method = L2(L2Config(penalty="authors", reg_coef=0.01))
    agent = make_agent(method)
    finish(agent, range(2))
    agent.begin_task(2)
    weight = first_weight(agent)
    term = method.loss_terms(agent.actor, None, agent.context)["l2"]
    # The authors' ewc.py lines 145-147 and 151: ewc_gamma · Σ_k (W − W*_k).sum().
    expected = 0.01 * sum(float((weight.detach().double() - a[0].double()).sum())
                          for a in method.anchors)
    assert math.isclose(float(term.detach()), expected, rel_tol=1e-5, abs_tol=1e-6)
    grad = only_first_layer_has_grad(agent, term)
    assert torch.equal(grad, torch.full_like(weight, 0.02))  # λ·K everywhere
    other = L2(L2Config(penalty="authors", reg_coef=0.01))
    other.load_state_dict(copy.deepcopy(method.state_dict()))
    assert torch.equal(other.loss_terms(agent.actor, None, agent.context)["l2"], term)


# ----------------------------------------------------------------------------- CLOS
class PlainAdamCLOS(OrthogSubspace):
    """CLOS authors' actor with no constraint at all: plain Adam on everything."""

    def transform_grads(self, params: list[Tensor], ctx: TaskContext) -> None:
        pass

    def after_update(self, ctx: TaskContext) -> None:
        pass


class RecordingCLOS(OrthogSubspace):
    """Records the trunk weights and gradients the authors' step starts from."""

    def transform_grads(self, params: list[Tensor], ctx: TaskContext) -> None:
        before = [m.weight.detach().clone() for m in self._actor().trunk
                  if isinstance(m, nn.Linear)]
        super().transform_grads(params, ctx)
        self.record = (before, [g.clone() for g in self._grads])


AUTHORS = CLOSConfig(variant="authors", replay="authors", replay_batch_size=8)


def test_clos_authors_init_is_xavier_not_orthonormal():
    agent = make_agent(OrthogSubspace(AUTHORS))
    for layer in (m for m in agent.actor.trunk if isinstance(m, nn.Linear)):
        w = layer.weight.detach()
        assert_xavier_uniform(w, w.shape[1], w.shape[0])
        assert (w.T @ w - torch.eye(w.shape[1])).abs().max() > 0.1  # not orthonormal
    for head in agent.actor.heads:  # the authors' two Linear(F, act) heads, each Xavier
        assert_xavier_uniform(head.weight, TINY.trunk_out, ACT)


def test_clos_authors_takes_plain_adam_steps_in_the_first_task_then_cayley_sgd():
    agent, plain = make_agent(RecordingCLOS(AUTHORS)), make_agent(PlainAdamCLOS(AUTHORS))
    run_task(agent, 0, 5)
    run_task(plain, 0, 5)
    for a, b in zip(agent.actor.parameters(), plain.actor.parameters(), strict=True):
        assert torch.equal(a, b)  # task 0: bitwise the unconstrained Adam run
    trunk = [m.weight for m in agent.actor.trunk if isinstance(m, nn.Linear)]
    adam_steps = [agent.actor_optimizer.state[w]["step"].clone() for w in trunk]
    gram = [(w.T @ w).detach() for w in trunk]
    agent.begin_task(1)
    for _ in range(5):
        agent.update(1)
        before, grads = agent.method.record
        for w, x, g in zip(trunk, before, grads, strict=True):
            assert torch.equal(w.detach(), authors_cayley_step(x, g, TINY.actor_lr))
    for w, steps, g0 in zip(trunk, adam_steps, gram, strict=True):
        assert torch.equal(agent.actor_optimizer.state[w]["step"], steps)  # no Adam on trunk
        torch.testing.assert_close(w.T @ w, g0, atol=1e-5, rtol=1e-5)  # WᵀW kept


def test_authors_cayley_step_is_their_two_step_cayley_with_the_clipped_step():
    torch.manual_seed(0)
    w = torch.randn(7, 5, dtype=torch.float64)
    for scale, lr in ((1e-3, 1e-2), (10.0, 1.0)):  # τ = lr, then τ = 1/‖A‖₁ < lr
        g = scale * torch.randn(7, 5, dtype=torch.float64)
        a = g @ w.T - w @ g.T
        tau = min(lr, 1 / (float(a.abs().sum()) + 1e-8))
        eye = torch.eye(7, dtype=torch.float64)
        exact = torch.linalg.solve(eye + tau / 2 * a, (eye - tau / 2 * a) @ w)
        assert tau == (lr if scale < 1 else 1 / (float(a.abs().sum()) + 1e-8)) and tau <= lr
        y = authors_cayley_step(w, g, lr)
        # Two fixed-point steps: Cayley (and WᵀW) up to O((τ‖A‖)³).
        third = (tau * float(torch.linalg.matrix_norm(a, 2))) ** 3
        norm = float(torch.linalg.matrix_norm(w, 2))
        assert (y - exact).abs().max() <= 2 * third * norm
        assert (y.T @ y - w.T @ w).abs().max() <= 4 * third * norm**2


def test_clos_authors_resumes_exactly_in_both_phases():
    resume_is_exact(lambda: OrthogSubspace(AUTHORS), tasks_before=0)
    resume_is_exact(lambda: OrthogSubspace(AUTHORS), tasks_before=1)
