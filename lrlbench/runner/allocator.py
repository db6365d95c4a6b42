"""Keep a long training process's resident memory flat: give glibc's free heap pages back.

glibc serves an allocation of at least its mmap threshold (128 KiB at start) by a separate
mmap, returned to the system when freed; but each time such a block is freed it raises the
threshold to the block's size, so later blocks of that size come from the heap, whose freed
pages stay resident. A SAC update allocates and frees tensors of a few hundred KiB thousands
of times a minute, in sizes that change with the number of past tasks (GEM's per-task
gradients); the heap fragments and the process's resident memory grows without any Python
object leaking. Measured on the `quick` grid (issue 16): two GEM workers grew to 10.7 and
13.3 GB in their third task and were killed by the OOM killer on a 24 GiB machine; in a probe
at the quick shapes, 600 updates of GEM's third task took a process from 557 to 867 MiB, and
to 491 MiB with `release_free_heap` at every episode's end, at a cost within noise
(`benchmarks/heap_release.py`: 0.99–1.04× GEM's update time). Fixing the threshold
instead (`mallopt`) also keeps memory flat but sends every such block through mmap and page
faults: GEM ran at half its speed.
It changes where memory lives, never what is computed.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable


def _malloc_trim() -> Callable[[int], int] | None:
    try:
        trim = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError, TypeError):  # not glibc: macOS, Windows, musl
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


_TRIM = _malloc_trim()


def release_free_heap() -> bool:
    """Return the heap's free pages to the system (glibc's `malloc_trim(0)`, which also
    releases whole free pages inside the heap); False where the C library has none."""
    if _TRIM is None:
        return False
    _TRIM(0)
    return True
