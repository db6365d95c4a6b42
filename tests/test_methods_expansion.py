"""APD: the reconstruction θ_t = σ ⊙ M_t + τ_t, what trains, sparsity from L1, the merged drift
term against its explicit sum, consolidation's tolerance, memory and caps, real sequences and
exact checkpoints."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from conftest import assert_same, run_lifelong
from torch import Tensor

from lrlbench.methods.apd import APD, SPARSE_ENTRY_BYTES, APDConfig
from lrlbench.methods.common import MIB
from lrlbench.methods.registry import get
from lrlbench.sac.agent import SACAgent
from lrlbench.sac.config import SACConfig

OBS, ACT, TASKS = 6, 3, 5
TINY = SACConfig(actor_hidden=(16, 16), trunk_out=24, critic_hidden=(16,), batch_size=16,
                 buffer_capacity=300, random_steps=0, learning_starts=16)



def make(seed: int = 0, **options: float) -> tuple[APD, SACAgent]:
    method = APD(APDConfig(**options))
    agent = SACAgent(OBS, ACT, TASKS, TINY, seed=seed, method=method)
    rng = np.random.default_rng(seed)
    for buffer in agent.buffers:
        n = 200
        fields = (rng.uniform(-1, 1, (n, OBS)), rng.uniform(-1, 1, (n, ACT)),
                  rng.standard_normal(n), rng.uniform(-1, 1, (n, OBS)), np.zeros(n))
        for row in zip(*fields, strict=True):
            buffer.add(*row)
    return method, agent


def train(agent: SACAgent, task: int, updates: int) -> None:
    agent.begin_task(task)
    for _ in range(updates):
        agent.update(task)
    agent.end_task(task)


def randomise(method: APD, task: int, seed: int) -> None:
    """Random non-zero mask logits and τ for ``task`` (as training would leave them)."""
    g = torch.Generator().manual_seed(seed)
    trunk = method.actor.trunk  # type: ignore[union-attr]
    with torch.no_grad():
        for v, t in zip(trunk.masks(task), trunk.taus(task), strict=True):
            v.copy_(torch.randn(v.shape, generator=g))
            t.copy_(0.05 * torch.randn(t.shape, generator=g))


def test_weights_are_reconstructed_as_sigma_times_mask_plus_tau():
    method, agent = make()
    randomise(method, 2, seed=1)
    trunk = method.actor.trunk  # type: ignore[union-attr]
    obs = torch.rand(8, OBS)
    x = obs.double()
    for w, s, v, t in zip(trunk.weights(2), trunk.sigma, trunk.masks(2), trunk.taus(2),
                          strict=True):
        expected = s.double() * torch.sigmoid(v.double())[:, None] + t.double()
        torch.testing.assert_close(w.double(), expected, atol=1e-7, rtol=0)
        x = torch.relu(x @ expected.T)
    torch.testing.assert_close(agent.actor.features(obs, 2).double(), x, atol=1e-6, rtol=0)
    # Every task starts from the engine's default trunk scale: θ_t = σ ⊙ ½.
    for w, s in zip(trunk.weights(3), trunk.sigma, strict=True):
        torch.testing.assert_close(w, 0.5 * s, atol=0, rtol=0)


def test_training_a_task_moves_only_sigma_its_mask_and_its_tau():
    method, agent = make()
    train(agent, 0, 10)
    trunk = method.actor.trunk  # type: ignore[union-attr]
    frozen = {name: p.detach().clone() for name, p in trunk.named_parameters()}
    train(agent, 1, 10)
    moved = {name for name, p in trunk.named_parameters() if not torch.equal(p, frozen[name])}
    layers = len(trunk.shapes)
    expected = {f"sigma.{i}" for i in range(layers)}
    expected |= {f"mask_logits.{layers + i}" for i in range(layers)}
    expected |= {f"tau.{layers + i}" for i in range(layers)}
    assert moved == expected


def test_l1_drives_tau_sparse():
    """Same seed and data, λ1 = 0 against a strong λ1: after the task's pruning, L1 leaves
    far fewer non-zero τ entries (and some σ-only reconstruction is kept as zero)."""
    nonzero = {}
    for coef in (0.0, 1.0):
        method, agent = make(l1_coef=coef)
        train(agent, 0, 150)
        taus = method.actor.trunk.taus(0)  # type: ignore[union-attr]
        nonzero[coef] = sum(int((t != 0).sum()) for t in taus) / sum(t.numel() for t in taus)
    assert nonzero[0.0] > 0.5
    assert nonzero[1.0] < 0.2 * nonzero[0.0]


def test_merged_drift_term_equals_the_explicit_sum_over_past_tasks():
    method, agent = make(drift_coef=3.0)
    trunk = method.actor.trunk  # type: ignore[union-attr]
    stored: list[list[Tensor]] = []
    for task in range(3):
        randomise(method, task, seed=10 + task)
        train(agent, task, 5)
        stored.append([w.detach().double() for w in trunk.weights(task)])
    agent.begin_task(3)
    with torch.no_grad():
        for s in trunk.sigma:
            s.add_(0.1 * torch.randn(s.shape, generator=torch.Generator().manual_seed(5)))
    terms = method.loss_terms(agent.actor, None, agent.context)  # type: ignore[arg-type]
    explicit = 3.0 * sum(
        (theta_star - w.double()).square().sum()
        for task in range(3)
        for theta_star, w in zip(stored[task], trunk.weights(task), strict=True)
    )
    torch.testing.assert_close(terms["apd_drift"].double(), explicit, rtol=1e-5, atol=1e-6)
    grads = torch.autograd.grad(terms["apd_drift"], list(trunk.sigma))
    ref_grads = torch.autograd.grad(explicit, list(trunk.sigma))
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g.double(), r.double(), rtol=1e-4, atol=1e-5)


def test_consolidation_groups_similar_tasks_and_moves_weights_by_at_most_half_the_gap():
    beta = 2e-3
    method, agent = make(consolidation_gap=beta, consolidate_every=5, prune_threshold=0.0)
    trunk = method.actor.trunk  # type: ignore[union-attr]
    g = torch.Generator().manual_seed(0)
    bases = [[0.05 * torch.randn(shape, generator=g) for shape in trunk.shapes] for _ in range(2)]
    for task in range(TASKS):
        if task < TASKS - 1:
            train(agent, task, 2)
        else:
            agent.begin_task(task)
        with torch.no_grad():  # tasks 0–2 near base 0, tasks 3–4 near base 1
            for t, b in zip(trunk.taus(task), bases[task >= 3], strict=True):
                t.copy_(b + beta / 4 * torch.randn(t.shape, generator=g))
                t.view(-1)[::7] += 0.01 * task  # entries that differ across every task
    before = [[w.detach().clone() for w in trunk.weights(t)] for t in range(TASKS)]
    obs = torch.rand(32, OBS, generator=g)
    actions = [agent.actor.deterministic(obs, t).detach() for t in range(TASKS)]
    entries_before = sum(int((x != 0).sum()) for t in range(TASKS) for x in trunk.taus(t))
    agent.end_task(TASKS - 1)  # the fifth task: consolidation runs
    for layer in range(len(trunk.shapes)):
        ids = trunk.clusters(layer).tolist()
        assert ids[0] == ids[1] == ids[2] != ids[3] == ids[4]
    for t in range(TASKS):
        for w, b in zip(trunk.weights(t), before[t], strict=True):
            assert (w - b).abs().max() <= beta / 2 + 1e-7
        # Stated tolerance on what the tasks do: deterministic actions within 1e-2.
        assert (agent.actor.deterministic(obs, t) - actions[t]).abs().max() < 1e-2
    # The shared entries are now stored once per cluster: far fewer entries in all.
    entries_after = sum(int((x != 0).sum()) for t in range(TASKS) for x in trunk.taus(t))
    for layer in range(len(trunk.shapes)):
        ids = trunk.clusters(layer).tolist()
        entries_after += sum(int((trunk.shared(layer)[ids.index(c)] != 0).sum())
                             for c in set(ids))
    assert entries_after < 0.6 * entries_before


def test_memory_bytes_count_masks_and_nonzero_tau_and_the_cap_is_honoured():
    method, agent = make()
    train(agent, 0, 5)
    trunk = method.actor.trunk  # type: ignore[union-attr]
    masks = sum(out for out, _ in trunk.shapes) * 4
    centre = sum(out * inp * 4 + out * 4 for out, inp in trunk.shapes) + 8
    nonzero = sum(int((t != 0).sum()) for t in trunk.taus(0))
    assert method.memory_bytes() == {0: masks + SPARSE_ENTRY_BYTES * nonzero + centre}
    # A cap that leaves room for only 10 of the next task's τ entries.
    cap = (2 * masks + SPARSE_ENTRY_BYTES * (nonzero + 10) + centre) / MIB
    capped, agent = make(memory_cap_mb=cap)
    train(agent, 0, 5)
    randomise(capped, 1, seed=3)
    train(agent, 1, 5)
    assert sum(capped.memory_bytes().values()) <= cap * MIB
    assert sum(int((t != 0).sum()) for t in capped.actor.trunk.taus(1)) == 10  # type: ignore
    with pytest.raises(ValueError, match="cannot hold the masks and drift centre"):
        _, agent = make(memory_cap_mb=centre / MIB)
        agent.begin_task(0)


def test_two_task_sequence_completes_with_finite_returns(suite):
    method = get("apd").build()
    result = run_lifelong(method)
    assert result.p.shape == (2, 2) and np.isfinite(result.p).all()
    assert set(method.memory_bytes()) == {0, 1}


def test_state_dict_roundtrips_exactly():
    """Checkpoint in the middle of a task after a consolidation (s = 2, one cluster) through
    torch.save and a weights_only load into a fresh agent; both continue bit-identically."""
    options = {"consolidate_every": 2, "clusters_per_consolidation": 1}
    method, agent = make(seed=4, **options)
    for task in range(2):
        randomise(method, task, seed=task)
        train(agent, task, 4)
    agent.begin_task(2)
    for _ in range(3):
        agent.update(2)
    buffer = io.BytesIO()
    torch.save(agent.state_dict(), buffer)
    buffer.seek(0)
    fresh_method, fresh = make(seed=4, **options)
    fresh.load_state_dict(torch.load(buffer, weights_only=True))
    saved, loaded = method.state_dict(), fresh_method.state_dict()
    assert saved.keys() == loaded.keys() and saved["tasks"] == loaded["tasks"] == [0, 1]
    assert saved["anchor_residual"] == loaded["anchor_residual"]
    for key in ("anchor_weight", "anchor"):
        assert all(torch.equal(a, b) for a, b in zip(saved[key], loaded[key], strict=True))
    assert fresh_method.memory_bytes() == method.memory_bytes()
    shared = fresh_method.actor.trunk.shared(0)  # type: ignore[union-attr]
    assert (shared[0] != 0).any() and torch.equal(shared[0], shared[1])
    obs = torch.rand(8, OBS)
    for task in (0, 1):  # the consolidated tasks read their τ̃ after the load too
        assert torch.equal(fresh.actor.features(obs, task), agent.actor.features(obs, task))
    for _ in range(3):
        assert fresh.update(2) == agent.update(2)
    assert_same(fresh.state_dict(), agent.state_dict())
