"""Training gives glibc's free heap pages back at every episode's end, so a fragmented heap does
not hold freed memory resident (`lrlbench.runner.allocator`: GEM workers grew to 13 GB)."""

from __future__ import annotations

import ctypes
import subprocess
import sys

import pytest

PROBE = """
import ctypes, os
from lrlbench.runner.allocator import release_free_heap

libc = ctypes.CDLL(None)
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]

def resident_mib():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

libc.free(libc.malloc(4 << 20))  # glibc's dynamic mmap threshold rises to 4 MiB: 1 MiB on heap
blocks = [libc.malloc(1 << 20) for _ in range(256)]
for b in blocks:
    ctypes.memset(b, 1, 1 << 20)
for b in blocks[:-1]:  # the last block pins the heap's top: only an explicit trim frees these
    libc.free(b)
before = resident_mib()
assert release_free_heap()
print(before - resident_mib())
"""


def _is_glibc() -> bool:
    try:
        return hasattr(ctypes.CDLL(None), "malloc_trim")
    except (OSError, TypeError):
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux") or not _is_glibc(),
                    reason="glibc's malloc only")
def test_freed_heap_memory_stops_being_resident() -> None:
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert float(out.stdout) > 200, out.stdout  # of the 255 MiB freed


def test_the_training_loop_releases_the_heap_at_every_episode_end(monkeypatch) -> None:
    from conftest import SEQUENCE, SUITE

    from lrlbench.envs import FlatEnv
    from lrlbench.methods.registry import get
    from lrlbench.runner import loop
    from lrlbench.runner.engine import task_envs
    from lrlbench.sac.agent import SACAgent

    calls: list[int] = []
    monkeypatch.setattr(loop, "release_free_heap", lambda: calls.append(1) or True)
    agent = SACAgent(FlatEnv.observation_dim, FlatEnv.action_dim, 1, SEQUENCE, seed=0,
                     method=get("sac").build())
    episodes = 3
    loop.train_tasks(agent, [task_envs(("T0",), SUITE, 0)[0].train], [0],
                     episodes * SUITE.timing.episode_steps)
    assert len(calls) == episodes
