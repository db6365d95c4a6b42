"""Which arithmetic precision a run uses, and `auto`: bf16 only where the hardware has it.

`auto` is resolved once, when an experiment (or a `train` run) is created, into the concrete
"fp32" or "bf16" stored in its SAC config: the protocol hash names the precision the numbers
were computed in, and resuming on another machine keeps it instead of re-deciding.
"""

from __future__ import annotations

from pathlib import Path

import torch

from lrlbench.sac.config import PRECISIONS

CHOICES = (*PRECISIONS, "auto")
"""What a user may ask for: a concrete precision, or `auto`."""

NATIVE_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})
"""CPU flags (/proc/cpuinfo) of native bf16 arithmetic: x86's AVX512-BF16 and AMX, Arm's BF16.
Without them oneDNN emulates bf16 on AVX-512 or falls back, and bf16 is slower than fp32."""


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The first processor's feature flags; empty where /proc/cpuinfo does not exist."""
    try:
        text = cpuinfo.read_text(errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip().lower() in ("flags", "features"):
            return frozenset(value.split())
    return frozenset()


def native_bf16(device: str) -> bool:
    """True where bf16 matmuls run in hardware on `device` ("cpu", "cuda", "cuda:N")."""
    if device.startswith("cuda"):
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    return bool(NATIVE_BF16_FLAGS & cpu_flags())


def resolve_precision(precision: str, device: str) -> str:
    """`precision` as stored in a config: "auto" becomes bf16 or fp32 for `device`."""
    if precision not in CHOICES:
        raise ValueError(f"precision = {precision!r} is invalid; it must be one of {CHOICES}")
    if precision != "auto":
        return precision
    return "bf16" if native_bf16(device) else "fp32"
