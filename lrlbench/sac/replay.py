"""Per-task replay buffer in preallocated torch storage."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor


class Batch(NamedTuple):
    """A sampled minibatch; ``reward`` and ``terminated`` have shape (batch,)."""

    obs: Tensor
    action: Tensor
    reward: Tensor
    next_obs: Tensor
    terminated: Tensor


class ReplayBuffer:
    """A ring buffer of transitions for one task, preallocated so adding never allocates.

    All fields share one float32 (capacity, 2*obs_dim + act_dim + 2) tensor, laid out as
    [obs | action | next_obs | reward | terminated]; ``obs``, ``action``, ... are column
    views of it. One row per transition means sampling is a single ``index_select``.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, capacity: int, device: torch.device | str = "cpu"
    ) -> None:
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.capacity = capacity
        self.device = torch.device(device)
        width = 2 * obs_dim + act_dim + 2
        # empty, not zeros: untouched pages are never committed, so ten idle task buffers
        # of paper size cost no memory until they fill.
        self.data = torch.empty(capacity, width, dtype=torch.float32, device=self.device)
        self._cols = _columns(obs_dim, act_dim)
        self.obs, self.action, self.next_obs, self.reward, self.terminated = (
            self.data[:, s] for s in self._cols
        )
        # Single-row writes go through numpy (several times cheaper than torch indexing): on
        # CPU straight into the storage, elsewhere into a staging row copied over once.
        cuda = self.device.type == "cuda"
        self._staging = None if self.device.type == "cpu" else torch.empty(width, pin_memory=cuda)
        # Recorded after each non-blocking copy from the staging row: the next add waits on it
        # (already passed in practice) before overwriting the row.
        self._copied = torch.cuda.Event() if cuda else None
        self._np = self.data.numpy() if self._staging is None else self._staging.numpy()[None]
        self.pos = 0
        self.size = 0
        self.num_added = 0

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes_per_transition(self) -> int:
        """Bytes one stored transition takes: (2*21 + 9 + 2) * 4 = 212 at the paper's shapes."""
        return self.data.shape[1] * self.data.element_size()

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
    ) -> None:
        """Write one transition in place, overwriting the oldest once full."""
        o, a, n, r, d = self._cols
        if self._copied is not None:
            self._copied.synchronize()
        row = self._np[0 if self._staging is not None else self.pos]
        row[o] = obs
        row[a] = action
        row[n] = next_obs
        row[r] = reward
        row[d] = terminated
        if self._staging is not None:
            self.data[self.pos].copy_(self._staging, non_blocking=self._copied is not None)
            if self._copied is not None:
                self._copied.record(torch.cuda.current_stream(self.device))
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)
        self.num_added += 1

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """Uniform sample (with replacement) of filled slots, drawn from ``generator``."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = torch.randint(self.size, (batch_size,), generator=generator, device=self.device)
        rows = self.data.index_select(0, idx)
        o, a, n, r, d = self._cols
        return Batch(rows[:, o], rows[:, a], rows[:, r], rows[:, n], rows[:, d])

    def state_dict(self) -> dict[str, Any]:
        """Only the filled rows, so a checkpoint of a young buffer stays small."""
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "capacity": self.capacity,
            "data": self.data[: self.size].cpu().clone(),
            "pos": self.pos,
            "size": self.size,
            "num_added": self.num_added,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a buffer saved by ``state_dict`` into this (same-shaped) buffer."""
        shape = (state["obs_dim"], state["act_dim"], state["capacity"])
        if shape != (self.obs_dim, self.act_dim, self.capacity):
            raise ValueError(
                f"replay state has (obs_dim, act_dim, capacity) = {shape}, "
                f"this buffer has {(self.obs_dim, self.act_dim, self.capacity)}"
            )
        size = state["size"]
        self.data[:size] = state["data"].to(self.device)
        self.pos = state["pos"]
        self.size = size
        self.num_added = state["num_added"]


def _columns(obs_dim: int, act_dim: int) -> tuple[slice, slice, slice, int, int]:
    """Column slices of obs, action, next_obs, and indices of reward, terminated."""
    a0 = obs_dim
    n0 = a0 + act_dim
    r = n0 + obs_dim
    return slice(0, a0), slice(a0, n0), slice(n0, r), r, r + 1
