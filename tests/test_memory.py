"""Giving the C heap's free pages back between stages (replay.runtime.memory)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

_FRAGMENTED = """
import os, numpy as np
from replay.runtime.memory import release_free_memory
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
big = np.ones(16 << 20, np.uint8); del big  # glibc now serves blocks below 16 MB from the heap
blocks = [np.ones(1 << 20, np.uint8) for _ in range(200)]
# Every other block freed: 100 MB of free chunks, each between two live blocks, so none merges with the top of
# the heap (the only part free() itself gives back) and their pages stay resident until trimmed. Small live
# arrays as the separators would not do: glibc serves them from the free fragments that start-up left lower in
# the heap, so the freed blocks would merge into the top and be returned at once.
del blocks[::2]
before = rss()
ok = release_free_memory()
print(ok, before, rss())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="malloc_trim is glibc's (Linux)")
def test_freed_heap_blocks_go_back_to_the_os() -> None:
    """In a fresh process: 100 MB of freed 1 MB arrays, each between two live ones, stay resident until
    release_free_memory, which gives them back (the pattern the pass's batches leave behind). The child runs
    with glibc's default malloc settings (no ``MALLOC_*_`` or ``GLIBC_TUNABLES`` from this environment)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", _FRAGMENTED], capture_output=True, text=True, check=True, env=env)
    ok, before, after = out.stdout.split()
    assert ok == "True"
    assert float(before) - float(after) > 75, (before, after)


_REUSE = """
import resource, numpy as np
from replay.runtime.memory import freed_memory_kept
def faults(work):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    work()
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
def batches():  # what a batch of the pass does: a few arrays of some MB, made, filled and freed
    for _ in range(20):
        a = [np.empty((4056, 80)) for _ in range(4)]
        for x in a:
            x.fill(1.0)
        del a
batches()
default = faults(batches)
with freed_memory_kept() as ok:
    batches()
    kept = faults(batches)
print(ok, default, kept)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt is glibc's (Linux)")
def test_keeping_freed_memory_stops_batches_refaulting_their_pages() -> None:
    """In a fresh process: 20 rounds of four 2.6 MB arrays made, filled and freed fault in their pages again
    and again under glibc's defaults (3,137 faults here), and not at all inside freed_memory_kept; with a
    MALLOC_ variable in the environment the setting is left alone."""
    # glibc's defaults: no MALLOC_*_ or GLIBC_TUNABLES from this environment (the CLI's entry point, imported by
    # other tests in this process, sets MALLOC_ARENA_MAX)
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}
    out = subprocess.run([sys.executable, "-c", _REUSE], capture_output=True, text=True, check=True, env=clean)
    ok, default, kept = out.stdout.split()
    assert ok == "True"
    assert int(default) > 1000 and int(kept) < 50, (default, kept)
    env = {**clean, "MALLOC_TRIM_THRESHOLD_": "131072"}
    out = subprocess.run([sys.executable, "-c", _REUSE], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.split()[0] == "False"


_ARROW = """
import os, pyarrow as pa
from replay.runtime.memory import release_free_memory
def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
# Record batches of a few MB, as a table's reader makes them, every other one kept: the pool keeps the freed ones'
# pages (its segments hold live batches too), and glibc's malloc_trim cannot see them.
batches = [pa.array([bytes(64)] * (1 << 15), pa.binary(64)) for _ in range(64)]  # 2 MB each
del batches[::2]
before = rss()
release_free_memory()
print(pa.default_memory_pool().backend_name, before, rss())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="malloc_trim is glibc's (Linux)")
def test_arrows_freed_pages_go_back_to_the_os() -> None:
    pytest.importorskip("pyarrow")
    out = subprocess.run([sys.executable, "-c", _ARROW], capture_output=True, text=True, check=True)
    backend, before, after = out.stdout.split()
    assert backend in {"mimalloc", "jemalloc", "system"}
    if backend == "system":
        pytest.skip("Arrow allocates through malloc here: the glibc test covers it")
    assert float(before) - float(after) > 40, (before, after)
