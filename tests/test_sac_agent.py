"""SACAgent: determinism, bit-identical resume in a fresh process, targets, hooks, learning.

Run as a script (``python tests/test_sac_agent.py resume CKPT OUT STOP THREADS``) it resumes a
checkpoint in a fresh process; the resume test uses that.
"""

from __future__ import annotations

import copy
import json
import os
import random
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import assert_xavier_uniform
from torch import Tensor

from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig
from lrlbench.sac.hooks import Method, TaskContext, overridden_hooks
from lrlbench.sac.networks import Actor, squashed_gaussian
from lrlbench.sac.replay import Batch

REPO = Path(__file__).resolve().parents[1]
OBS, ACT, TASKS = 6, 3, 3
STEPS_PER_TASK = 100
TINY = SACConfig(
    actor_hidden=(32, 32),
    trunk_out=48,
    critic_hidden=(32, 32),
    batch_size=32,
    random_steps=40,
    learning_starts=32,
    buffer_capacity=500,
    alpha_mode="auto",
)


class AnchorMethod(Method):
    """A stateful method using every per-update hook: an L2 pull towards the last task's trunk."""

    def __init__(self) -> None:
        self.anchor: list[Tensor] = []
        self.updates = 0

    def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
        if not self.anchor:
            return {}
        pull = sum(
            ((p - a) ** 2).sum() for p, a in zip(actor.trunk.parameters(), self.anchor, strict=True)
        )
        return {"l2": 10.0 * pull}  # type: ignore[dict-item]

    def transform_grads(self, params: list[Tensor], ctx: TaskContext) -> None:
        for p in params:
            if p.grad is not None:
                p.grad.clamp_(-1.0, 1.0)

    def after_update(self, ctx: TaskContext) -> None:
        self.updates += 1

    def after_task(self, ctx: TaskContext) -> None:
        self.anchor = [p.detach().clone() for p in ctx.agent.actor.trunk.parameters()]

    def state_dict(self) -> dict[str, Any]:
        return {"anchor": self.anchor, "updates": self.updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.anchor, self.updates = list(state["anchor"]), state["updates"]


def obs_at(step: int) -> np.ndarray:
    return np.sin(0.37 * step + np.arange(OBS, dtype=np.float64))


def drive(agent: SACAgent, start: int, stop: int) -> None:
    """Run the agent over a stateless toy environment from global step ``start`` to ``stop``.

    Uses explore/observe/update/task boundaries and Python's ``random`` (in the reward), so a
    resume must restore every random stream to match.
    """
    for step in range(start, stop):
        task, t = divmod(step, STEPS_PER_TASK)
        if t == 0:
            agent.begin_task(task)
        obs = obs_at(step)
        action = agent.explore(obs, task)
        reward = -float(np.sum((action - 0.5 * obs[:ACT]) ** 2)) + 0.01 * random.random()
        agent.observe(task, obs, action, reward, obs_at(step + 1), t % 10 == 9)
        if agent.can_update(task):
            agent.update(task)
        if t == STEPS_PER_TASK - 1:
            agent.end_task(task)


def make(seed: int = 0, config: SACConfig = TINY, method: Method | None = None) -> SACAgent:
    return SACAgent(OBS, ACT, TASKS, config, seed, AnchorMethod() if method is None else method)


def tensors(agent: SACAgent) -> dict[str, Tensor]:
    """Copies of the learned and target tensors in ``agent.state_dict()``, by dotted path."""
    state = agent.state_dict()
    out = {f"actor.{k}": v.clone() for k, v in state["actor"].items()}
    for key in ("critics", "critic_targets"):
        for t, critic in enumerate(state[key]):
            out |= {f"{key}.{t}.{k}": v.clone() for k, v in critic.items()}
    return out | {f"log_alpha.{t}": v.clone() for t, v in enumerate(state["log_alpha"])}


def assert_same_tensors(a: dict[str, Tensor], b: dict[str, Tensor]) -> None:
    assert a.keys() == b.keys()
    different = [k for k in a if not torch.equal(a[k], b[k])]
    assert not different, f"tensors differ: {different[:5]}"


def fill(agent: SACAgent, task: int, n: int, terminated: bool, seed: int = 0) -> None:
    """n random transitions whose reward is a smooth function of (obs, action)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        obs = rng.uniform(-1, 1, agent.obs_dim)
        action = rng.uniform(-1, 1, agent.act_dim)
        reward = float(np.tanh(obs[:2].sum()) + 0.5 * action[0])
        agent.observe(task, obs, action, reward, rng.uniform(-1, 1, agent.obs_dim), terminated)



# --------------------------------------------------------------------------- determinism
def test_same_seed_gives_bit_identical_parameters_and_another_seed_does_not() -> None:
    global_state = torch.get_rng_state()
    runs = []
    for seed in (0, 0, 1):
        random.seed(0)
        agent = make(seed)
        drive(agent, 0, 150)
        runs.append(tensors(agent))
    assert_same_tensors(runs[0], runs[1])
    assert all(not torch.equal(runs[0][k], runs[2][k]) for k in runs[0] if "log_alpha" not in k)
    assert torch.equal(torch.get_rng_state(), global_state)  # the global RNG is never used


def test_resume_in_a_fresh_process_is_bit_identical(tmp_path: Path) -> None:
    random.seed(0)
    agent = make()
    drive(agent, 0, 150)
    torch.save(agent.state_dict(), tmp_path / "ckpt.pt")
    drive(agent, 150, 300)
    out = tmp_path / "resumed.pt"
    path = os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])
    env = {**os.environ, "PYTHONPATH": path}
    subprocess.run(
        [
            sys.executable,
            __file__,
            "resume",
            str(tmp_path / "ckpt.pt"),
            str(out),
            "300",
            str(torch.get_num_threads()),
        ],
        check=True,
        env=env,
        cwd=REPO,
        timeout=120,
    )
    resumed = torch.load(out, weights_only=True)
    assert_same_tensors(tensors(agent), resumed["tensors"])
    assert resumed["counters"] == [agent.env_steps, agent.num_updates, agent.method.updates]
    assert torch.equal(resumed["torch_rng"], agent.generator.get_state())
    assert resumed["numpy_rng"] == agent.np_rng.bit_generator.state


def _resume(ckpt: str, out: str, stop: int, threads: int) -> None:
    torch.set_num_threads(threads)
    agent = make(seed=12345)  # a different seed: everything must come from the checkpoint
    agent.load_state_dict(torch.load(ckpt, weights_only=True))
    drive(agent, agent.env_steps, stop)
    state = {
        "tensors": tensors(agent),
        "counters": [agent.env_steps, agent.num_updates, agent.method.updates],
        "torch_rng": agent.generator.get_state(),
        "numpy_rng": agent.np_rng.bit_generator.state,
    }
    torch.save(state, out)


def test_checkpoint_survives_safe_loading_and_refuses_another_config(tmp_path: Path) -> None:
    agent = make()
    drive(agent, 0, 60)
    torch.save(agent.state_dict(), tmp_path / "c.pt")
    state = torch.load(tmp_path / "c.pt", weights_only=True)
    assert state["buffers"][0]["data"].shape[0] == 60  # only the filled rows are stored
    other = SACAgent(OBS, ACT, TASKS, SACConfig(**{**TINY.to_dict(), "gamma": 0.9}), 0)
    with pytest.raises(ValueError, match="gamma"):
        other.load_state_dict(state)


def test_checkpoint_refuses_a_method_whose_settings_changed(tmp_path: Path) -> None:
    """A method's defaults are not in the protocol's hash (only a user's options are): a
    checkpoint records every setting, and an lrlbench whose EWC defaults differ refuses it."""
    from lrlbench.methods import registry

    def ewc_agent(options: dict[str, Any] | None) -> SACAgent:
        return SACAgent(OBS, ACT, TASKS, TINY, 0, method=registry.get("ewc").build(options))

    torch.save(ewc_agent(None).state_dict(), tmp_path / "c.pt")
    state = torch.load(tmp_path / "c.pt", weights_only=True)
    with pytest.raises(ValueError, match=r"ewc settings differ .* \['reg_coef'\]"):
        ewc_agent({"reg_coef": 1.0}).load_state_dict(state)
    ewc_agent(None).load_state_dict(state)
    del state["method_config"]  # a checkpoint from before it was recorded
    ewc_agent({"reg_coef": 1.0}).load_state_dict(state)


# --------------------------------------------------------------------------- losses
def test_td_target_matches_a_hand_computation() -> None:
    config = SACConfig(**{**TINY.to_dict(), "alpha_mode": "fixed", "alpha": 0.3, "gamma": 0.9})
    agent = SACAgent(OBS, ACT, TASKS, config, 0)
    fill(agent, 1, 64, terminated=False)
    batch = agent.buffers[1].sample(64, agent.generator)
    batch = batch._replace(terminated=(torch.arange(64) % 4 == 0).float())
    state = agent.generator.get_state()
    target = agent.td_target(1, batch)

    agent.generator.set_state(state)
    with torch.no_grad():
        mean, log_std = agent.actor.head(agent.actor.trunk(batch.next_obs), 1)
        u = mean + log_std.exp() * torch.randn(mean.shape, generator=agent.generator)
        log_prob = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1)
        log_prob -= torch.log(1 - torch.tanh(u) ** 2).sum(-1)
        q = agent.critic_targets[1](batch.next_obs, torch.tanh(u))
        soft_value = torch.minimum(q[0], q[1]) - 0.3 * log_prob
    expected = batch.reward + 0.9 * (1 - batch.terminated) * soft_value
    torch.testing.assert_close(target, expected, rtol=1e-5, atol=1e-5)
    done = batch.terminated.bool()
    assert torch.equal(target[done], batch.reward[done])  # no bootstrap past a true end


def test_critic_loss_decreases_on_a_fixed_set() -> None:
    agent = SACAgent(OBS, ACT, 1, TINY, 0)
    fill(agent, 0, 64, terminated=True)  # the targets are the rewards, fixed
    buffer = agent.buffers[0]
    obs, action, reward = buffer.obs[:64], buffer.action[:64], buffer.reward[:64]

    def mse() -> float:
        with torch.no_grad():
            return (agent.critics[0](obs, action) - reward).square().mean().item()

    before = mse()
    for _ in range(300):
        agent.update(0)
    assert mse() < 0.1 * before


def test_auto_alpha_falls_while_entropy_is_above_target() -> None:
    agent = SACAgent(OBS, ACT, 1, TINY, 0)
    fill(agent, 0, 64, terminated=False)
    metrics = [agent.update(0) for _ in range(50)]
    assert metrics[0]["entropy"] > agent.target_entropy
    assert agent.alpha(0) < 0.99 * TINY.alpha
    assert metrics[-1]["alpha"] == pytest.approx(agent.alpha(0))


def test_bf16_updates_run_and_stay_finite() -> None:
    agent = SACAgent(OBS, ACT, 1, SACConfig(**{**TINY.to_dict(), "precision": "bf16"}), 0)
    fill(agent, 0, 64, terminated=False)
    before = tensors(agent)
    metrics = [agent.update(0) for _ in range(20)]
    assert all(np.isfinite(v) for m in metrics for v in m.values())
    after = tensors(agent)
    assert all(after[k].dtype == torch.float32 for k in after)
    assert not torch.equal(before["actor.trunk.0.weight"], after["actor.trunk.0.weight"])


def test_past_actor_loss_is_each_tasks_own_loss_and_follows_their_critics() -> None:
    """The batched loss of several tasks equals the mean of their own SAC actor losses, also
    after one of them trained and after a checkpoint was loaded (the stacked critics and
    temperatures are a snapshot the agent must rebuild)."""
    agent = SACAgent(OBS, ACT, TASKS, TINY, 0)
    for task in range(TASKS):
        fill(agent, task, 64, terminated=False, seed=task)
    tasks = [2, 0]
    obs = torch.rand(2, 5, OBS) * 2 - 1
    noise = torch.randn(2, 5, ACT, generator=torch.Generator().manual_seed(0))

    def own_losses(entropy: bool = True) -> Tensor:
        losses = []
        for row, k in enumerate(tasks):
            mean, log_std = agent.actor.head(agent.actor.features(obs[row], k), k)
            action, log_prob = squashed_gaussian(mean, log_std, noise[row])
            q = agent.critics[k](obs[row], action)
            alpha = agent.log_alpha[k].exp() if entropy else 0.0
            losses.append((alpha * log_prob - torch.minimum(q[0], q[1])).mean())
        return torch.stack(losses).mean()

    saved = copy.deepcopy(agent.state_dict())
    first = agent.past_actor_loss(tasks, obs, noise)
    torch.testing.assert_close(first, own_losses())
    # Without the entropy term (the authors' A-GEM/GEM reference loss): − min Q alone.
    torch.testing.assert_close(agent.past_actor_loss(tasks, obs, noise, entropy=False),
                               own_losses(entropy=False))
    for _ in range(5):
        agent.update(2)
    trained = agent.past_actor_loss(tasks, obs, noise)
    assert not torch.equal(trained, first)
    torch.testing.assert_close(trained, own_losses())
    agent.load_state_dict(saved)
    assert torch.equal(agent.past_actor_loss(tasks, obs, noise), first)


# --------------------------------------------------------------------------- heads and hooks
def test_only_the_current_tasks_head_and_critic_change() -> None:
    agent = SACAgent(OBS, ACT, TASKS, TINY, 0)
    fill(agent, 0, 64, terminated=False)
    fill(agent, 1, 64, terminated=False, seed=1)
    for _ in range(10):  # gives head 0 Adam momentum that must not leak into task 1's updates
        agent.update(0)
    before = tensors(agent)
    for _ in range(10):
        agent.update(1)
    after = tensors(agent)
    changed = {k for k in after if not torch.equal(before[k], after[k])}
    expected = {
        k
        for k in after
        if k.startswith(("actor.trunk", "actor.heads.1", "critics.1.", "critic_targets.1.",
                         "log_alpha.1"))
    }
    assert changed == expected
    assert all(p.grad is None for t in (0, 2) for p in agent.actor.heads[t].parameters())


class RecordingMethod(Method):
    def __init__(self) -> None:
        self.calls: list[str] = []

    def before_task(self, ctx: TaskContext) -> None:
        self.calls.append(f"before_task {ctx.task} {ctx.seen_tasks}")

    def actor_batch(self, batch: Batch, ctx: TaskContext) -> Batch:
        self.calls.append("actor_batch")
        return batch

    def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
        self.calls.append("loss_terms")
        return {"pull": 1e6 * actor.heads[ctx.task].bias[0]}

    def transform_grads(self, params: list[Tensor], ctx: TaskContext) -> None:
        self.calls.append("transform_grads")

    def after_update(self, ctx: TaskContext) -> None:
        self.calls.append("after_update")

    def after_task(self, ctx: TaskContext) -> None:
        self.calls.append(f"after_task {ctx.task} step {ctx.global_step}")


def test_hooks_run_in_the_documented_order_and_loss_terms_count() -> None:
    method = RecordingMethod()
    agent = SACAgent(OBS, ACT, TASKS, TINY, 0, method)
    agent.begin_task(2)
    fill(agent, 2, 64, terminated=False)
    bias = agent.actor.heads[2].bias[0].item()
    metrics = [agent.update(2) for _ in range(10)]
    agent.end_task(2)
    per_update = ["actor_batch", "loss_terms", "transform_grads", "after_update"]
    assert method.calls == ["before_task 2 [2]", *per_update * 10, "after_task 2 step 64"]
    assert metrics[0]["pull"] == pytest.approx(1e6 * bias, rel=1e-6)
    # The term dominates the gradient, so Adam moves the bias down by ~lr every update.
    drop = bias - agent.actor.heads[2].bias[0].item()
    assert 9.5 * TINY.actor_lr < drop < 10.5 * TINY.actor_lr


def test_only_overridden_hooks_are_detected() -> None:
    class OnlyLoss(Method):
        def loss_terms(self, actor: Actor, batch: Batch, ctx: TaskContext) -> dict[str, Tensor]:
            return {}

    assert overridden_hooks(Method()) == frozenset()
    assert overridden_hooks(OnlyLoss()) == {"loss_terms"}
    assert overridden_hooks(RecordingMethod()) == {
        "actor_batch",
        "loss_terms",
        "transform_grads",
        "after_update",
    }


def test_transform_grads_acts_before_the_actor_step() -> None:
    class ZeroGrads(Method):
        def transform_grads(self, params: list[Tensor], ctx: TaskContext) -> None:
            for p in params:
                if p.grad is not None:
                    p.grad.zero_()

    agent = SACAgent(OBS, ACT, 1, TINY, 0, ZeroGrads())
    fill(agent, 0, 64, terminated=False)
    actor = {k: v.clone() for k, v in agent.actor.state_dict().items()}
    critic = agent.critics[0].weights[0].clone()
    for _ in range(5):
        agent.update(0)
    assert all(torch.equal(actor[k], v) for k, v in agent.actor.state_dict().items())
    assert not torch.equal(critic, agent.critics[0].weights[0])


def test_actor_batch_feeds_the_actor_loss_but_not_the_critic() -> None:
    class PoisonActorBatch(Method):
        def actor_batch(self, batch: Batch, ctx: TaskContext) -> Batch:
            return batch._replace(obs=torch.full_like(batch.obs, float("nan")))

    agent = SACAgent(OBS, ACT, 1, TINY, 0, PoisonActorBatch())
    fill(agent, 0, 64, terminated=False)
    agent.update(0)
    assert torch.isnan(agent.actor.trunk[0].weight).all()
    assert all(torch.isfinite(p).all() for p in agent.critics[0].parameters())


# --------------------------------------------------------------------------- acting
def test_act_returns_bounded_float32_and_deterministic_mode_draws_no_noise() -> None:
    agent = make()
    obs = obs_at(3)
    state = agent.generator.get_state()
    a1 = agent.act(obs, 1, deterministic=True)
    a2 = agent.act(obs.astype(np.float32), 1, deterministic=True)
    assert torch.equal(agent.generator.get_state(), state)
    assert a1.dtype == np.float32 and a1.shape == (ACT,) and np.array_equal(a1, a2)
    samples = np.stack([agent.act(obs, 1, deterministic=False) for _ in range(50)])
    assert np.abs(samples).max() <= 1.0 and samples.std(axis=0).min() > 0.05
    assert not torch.equal(agent.generator.get_state(), state)


def test_random_actions_are_uniform_and_seeded() -> None:
    a, b = make(seed=3), make(seed=3)
    xs = np.stack([a.random_action() for _ in range(2000)])
    assert np.array_equal(xs[:5], np.stack([b.random_action() for _ in range(5)]))
    assert xs.dtype == np.float32 and xs.min() >= -1 and xs.max() <= 1
    assert abs(xs.mean()) < 0.05 and xs.std() == pytest.approx(1 / np.sqrt(3), abs=0.02)


def test_explore_is_uniform_for_the_first_random_steps() -> None:
    agent = make()
    agent.np_rng = np.random.default_rng(99)
    reference = np.random.default_rng(99)
    for _ in range(TINY.random_steps):
        assert np.array_equal(
            agent.explore(obs_at(0), 0), reference.uniform(-1, 1, ACT).astype(np.float32)
        )
        agent.observe(0, obs_at(0), np.zeros(ACT), 0.0, obs_at(1), False)
    state = agent.generator.get_state()
    agent.explore(obs_at(0), 0)
    assert not torch.equal(agent.generator.get_state(), state)  # now sampled from the policy


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_asking_for_cuda_without_it_is_a_clear_error() -> None:
    with pytest.raises(RuntimeError, match="CUDA is not available"):
        SACAgent(OBS, ACT, 1, SACConfig(device="cuda"), 0)


# --------------------------------------------------------------------------- learning
def test_learns_a_contextual_bandit() -> None:
    """Reward -||a - a*(obs)||^2 with a true end each step: the policy must find a*."""
    weights = np.random.default_rng(0).normal(size=(2, 4))

    def best(obs: np.ndarray) -> np.ndarray:
        return 0.8 * np.tanh(obs @ weights.T)

    config = SACConfig(
        actor_hidden=(64, 64),
        trunk_out=64,
        critic_hidden=(64, 64),
        batch_size=64,
        actor_lr=1e-3,
        critic_lr=1e-3,
        alpha=0.02,
        random_steps=200,
        learning_starts=64,
        buffer_capacity=5000,
    )
    agent = SACAgent(4, 2, 1, config, seed=0)
    test_obs = np.random.default_rng(1).uniform(-1, 1, (256, 4))

    def score() -> float:
        actions = np.stack([agent.act(o, 0, deterministic=True) for o in test_obs])
        return float(-np.sum((actions - best(test_obs)) ** 2, axis=1).mean())

    initial = score()
    rng = np.random.default_rng(2)
    for _ in range(700):
        obs = rng.uniform(-1, 1, 4)
        action = agent.explore(obs, 0)
        reward = -float(np.sum((action - best(obs)) ** 2))
        agent.observe(0, obs, action, reward, rng.uniform(-1, 1, 4), True)
        if agent.can_update(0):
            agent.update(0)
    final = score()
    assert final > -0.05, (initial, final)
    assert final > initial + 0.1, (initial, final)


# --------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("gamma", 1.5),
        ("tau", 0.0),
        ("batch_size", 0),
        ("batch_size", 2.5),
        ("alpha_mode", "learned"),
        ("precision", "fp16"),
        ("device", "tpu"),
        ("actor_hidden", (256, 0)),
        ("critic_hidden", ()),
        ("log_std_max", -30.0),
        ("random_steps", -1),
        ("actor_lr", 0),
        ("alpha", -0.1),
        ("buffer_capacity", True),
    ],
)
def test_config_errors_name_the_field_and_the_value(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"SACConfig\.{field} = ") as info:
        SACConfig(**{field: value})
    assert repr(value) in str(info.value)


def test_config_defaults_follow_the_paper_and_round_trip_through_json() -> None:
    config = SACConfig()
    assert config.actor_hidden == config.critic_hidden == (256, 256)
    assert config.trunk_out == 512
    assert (config.gamma, config.tau, config.batch_size, config.alpha) == (0.99, 0.005, 256, 0.2)
    assert (config.random_steps, config.buffer_capacity) == (10_000, 100_000)
    custom = SACConfig(actor_hidden=(64, 32), alpha_mode="auto", precision="bf16")
    assert SACConfig.from_dict(json.loads(json.dumps(custom.to_dict()))) == custom
    with pytest.raises(ValueError, match="unknown fields"):
        SACConfig.from_dict({"gama": 0.9})


if __name__ == "__main__":
    if sys.argv[1] == "resume":
        _resume(sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))


def test_xavier_initialisation_is_the_authors_and_leaves_a_methods_own_actor_alone() -> None:
    """`sac.init=xavier`: Xavier-uniform bounds on the default actor (heads as their mean and
    log-std halves) and on every critic layer, seeded like the default; CLOS keeps its
    orthonormal trunk."""
    from lrlbench.methods.registry import get

    config = SACConfig(init="xavier")
    agent = SACAgent(21, 9, 2, config, seed=0)
    first = agent.actor.trunk[0].weight
    assert_xavier_uniform(first, 21, first.shape[0])
    head = agent.actor.heads[0].weight
    assert_xavier_uniform(head, head.shape[1], 9)
    for w in agent.critics[1].weights:
        assert_xavier_uniform(w, w.shape[2], w.shape[1])
    again = SACAgent(21, 9, 2, config, seed=0)
    assert torch.equal(again.actor.trunk[0].weight, first)  # deterministic from the seed
    clos = SACAgent(21, 9, 2, config, seed=0, method=get("clos").build())
    w = clos.actor.trunk[0].weight
    torch.testing.assert_close(w.T @ w, torch.eye(w.shape[1]), atol=1e-5, rtol=0)
    assert "init" not in SACConfig().to_dict()  # the default keeps older protocols' hashes
