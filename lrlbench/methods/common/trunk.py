"""Per-sample and per-task trunk gradients without a Jacobian (EWC's Fisher, GEM's rows).

For a Linear layer z = Wx, ∂L/∂W = (∂L/∂z)ᵀ x: recording each trunk layer's input x and output
z in the forward pass (``tap_linears``) lets one backward to the z's give every sample's or
every task's weight gradient as an outer product or one batched matmul.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn

from lrlbench.sac.networks import Actor


def trunk_linears(actor: Actor) -> list[nn.Linear]:
    """The trunk's Linear layers, checked to hold every trunk parameter."""
    linears = [m for m in actor.trunk.modules() if isinstance(m, nn.Linear)]
    owned = {id(p) for m in linears for p in m.parameters(recurse=False)}
    if owned != {id(p) for p in actor.trunk.parameters()}:
        raise TypeError(
            "per-sample trunk gradients need every trunk parameter inside an nn.Linear "
            f"(found {type(actor.trunk).__name__} with parameters elsewhere)"
        )
    return linears


@contextmanager
def tap_linears(linears: list[nn.Linear]) -> Iterator[list[tuple[nn.Linear, Tensor, Tensor]]]:
    """Record (layer, input, output) of every call of ``linears`` inside the block."""
    taps: list[tuple[nn.Linear, Tensor, Tensor]] = []
    handles = [
        m.register_forward_hook(lambda m, inputs, output: taps.append((m, inputs[0], output)))
        for m in linears
    ]
    try:
        yield taps
    finally:
        for handle in handles:
            handle.remove()


def check_taps(taps: list[tuple[nn.Linear, Tensor, Tensor]], linears: list[nn.Linear]) -> None:
    """Each layer must run exactly once per forward, on (rows, features) inputs."""
    if sorted(id(m) for m, _, _ in taps) != sorted(id(m) for m in linears):
        raise TypeError("per-sample trunk gradients need each trunk Linear called once per pass")
    if any(x.dim() != 2 for _, x, _ in taps):
        raise TypeError("per-sample trunk gradients need 2-D (rows, features) layer inputs")


def flat(tensors: list[Tensor]) -> Tensor:
    """One vector of ``tensors``' entries, in order."""
    return torch.cat([t.reshape(-1) for t in tensors])
