"""Replay buffer: ring semantics, sampling bounds, batch writes and compact checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lrlbench.sac.replay import ReplayBuffer

OBS, ACT = 3, 2


def transition(i: int) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, bool]:
    """A transition whose every field encodes its index, so rows can be identified."""
    return (
        np.full(OBS, i, dtype=np.float64),
        np.full(ACT, -i, dtype=np.float32),
        float(10 * i),
        np.full(OBS, i + 0.5),
        i % 2 == 1,
    )


def filled(capacity: int, n: int) -> ReplayBuffer:
    buffer = ReplayBuffer(OBS, ACT, capacity)
    for i in range(n):
        buffer.add(*transition(i))
    return buffer


def test_paper_shapes_take_212_bytes_per_transition() -> None:
    assert ReplayBuffer(21, 9, 10).nbytes_per_transition == 212


def test_add_stores_every_field_in_place() -> None:
    buffer = filled(4, 2)
    assert len(buffer) == 2 and buffer.pos == 2
    assert buffer.obs[1].tolist() == [1.0] * OBS
    assert buffer.action[1].tolist() == [-1.0] * ACT
    assert buffer.reward[:2].tolist() == [0.0, 10.0]
    assert buffer.next_obs[1].tolist() == [1.5] * OBS
    assert buffer.terminated[:2].tolist() == [0.0, 1.0]
    assert buffer.obs.data_ptr() == buffer.data.data_ptr()  # a view, not a copy


def test_wrap_around_overwrites_the_oldest() -> None:
    buffer = filled(5, 7)
    assert len(buffer) == 5 and buffer.pos == 2 and buffer.num_added == 7
    # Slots 0 and 1 now hold transitions 5 and 6; slots 2..4 still hold 2..4.
    assert buffer.obs[:, 0].tolist() == [5.0, 6.0, 2.0, 3.0, 4.0]
    assert buffer.reward.tolist() == [50.0, 60.0, 20.0, 30.0, 40.0]


def test_samples_only_filled_slots_and_covers_them_all() -> None:
    buffer = filled(100, 10)
    batch = buffer.sample(5000, torch.Generator().manual_seed(0))
    ids = batch.obs[:, 0]
    assert set(ids.tolist()) == set(range(10))
    counts = torch.bincount(ids.long(), minlength=10)
    assert counts.min() > 400 and counts.max() < 600  # uniform: 500 expected each
    # Each row is one consistent transition.
    assert torch.equal(batch.reward, 10 * ids)
    assert torch.equal(batch.action[:, 0], -ids)
    assert torch.equal(batch.next_obs[:, 0], ids + 0.5)
    assert torch.equal(batch.terminated, ids % 2)
    assert batch.reward.shape == batch.terminated.shape == (5000,)


def test_after_wrap_samples_only_the_newest_capacity_transitions() -> None:
    buffer = filled(8, 21)
    ids = buffer.sample(2000, torch.Generator().manual_seed(1)).obs[:, 0]
    assert set(ids.tolist()) == set(range(13, 21))


def test_sampling_is_reproducible_from_the_generator() -> None:
    buffer = filled(50, 50)
    first = buffer.sample(32, torch.Generator().manual_seed(3))
    second = buffer.sample(32, torch.Generator().manual_seed(3))
    assert all(torch.equal(a, b) for a, b in zip(first, second, strict=True))


def test_sampling_an_empty_buffer_is_an_error() -> None:
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(OBS, ACT, 4).sample(2, torch.Generator())


def test_state_dict_keeps_only_the_filled_part_and_round_trips() -> None:
    buffer = filled(10, 4)
    state = buffer.state_dict()
    assert state["data"].shape == (4, buffer.data.shape[1])
    restored = ReplayBuffer(OBS, ACT, 10)
    restored.load_state_dict(state)
    assert (restored.pos, restored.size, restored.num_added) == (4, 4, 4)
    assert torch.equal(restored.data[:4], buffer.data[:4])
    for buf in (buffer, restored):
        for i in range(4, 13):
            buf.add(*transition(i))
    assert torch.equal(restored.data, buffer.data) and restored.pos == buffer.pos


def test_load_rejects_a_differently_shaped_buffer() -> None:
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(OBS, ACT, 11).load_state_dict(filled(10, 2).state_dict())
