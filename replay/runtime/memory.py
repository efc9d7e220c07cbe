"""Give the C heap's free memory back to the operating system between the main job's stages (glibc only).

numpy allocates arrays through the C allocator. glibc serves a large block with its own ``mmap`` (returned to
the OS when it is freed) only above a threshold that it raises, up to 32 MB, each time such a block is freed.
After the first stages have freed their big temporaries, the arrays of a few hundred kB to a few MB that
every batch makes come from the heap instead, and the heap keeps the pages it no longer uses. So the
process's resident memory after a stage was the largest it had been, not what it still held. Trimmed after
the pass, after each predictor's evaluation and after the annotated MCAP, the main job on the 90 MB benchmark
log peaks at 641 MB instead of 737 MB, in the same time (``docs/performance.md``). Fixing the threshold
instead (``MALLOC_MMAP_THRESHOLD_=131072``) gave 667 MB but made the job 15 % slower (36.7 s against 31 s).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import sys
from collections.abc import Callable, Iterator

_TRIM: list[Callable[[int], int] | None] = []
_MALLOPT: list[Callable[[int, int], int] | None] = []
# glibc's mallopt parameters (malloc.h) and the environment variables that set them at start-up.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8
_MALLOC_ENV = ("MALLOC_TRIM_THRESHOLD_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_")
ARENAS = 4
"""glibc malloc arenas at most, set by :func:`bound_malloc_arenas` (the CLI's entry point)."""


def _libc_function(name: str, argtypes: list) -> Callable | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = getattr(ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6"), name)
    except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
        return None
    fn.argtypes, fn.restype = argtypes, ctypes.c_int
    return fn


def _mallopt() -> Callable[[int, int], int] | None:
    if not _MALLOPT:
        _MALLOPT.append(_libc_function("mallopt", [ctypes.c_int, ctypes.c_int]))
    return _MALLOPT[0]


def bound_malloc_arenas(n: int = ARENAS) -> bool:
    """Let glibc make at most ``n`` malloc arenas (unless ``MALLOC_ARENA_MAX`` sets it); False where not set.

    glibc gives each new thread that allocates an arena of its own, up to 8 per core, and each reserves 64 MB
    of address space: with the pass's threads, Arrow's and Rerun's, the demo log's job reserved 13 of them,
    about 0.9 GB, for a few MB used. Under a memory cap (``ulimit -v``) that reservation is what runs out.
    With 4, the job reserves 1.7 GB instead of 2.4 GB, at the same resident memory. Call it before the threads
    start (arenas already made stay).
    """
    if "MALLOC_ARENA_MAX" in os.environ:
        return False
    fn = _mallopt()
    return fn is not None and fn(_M_ARENA_MAX, int(n)) == 1


def _malloc_trim() -> Callable[[int], int] | None:
    if not _TRIM:
        _TRIM.append(_libc_function("malloc_trim", [ctypes.c_size_t]))
    return _TRIM[0]


@contextlib.contextmanager
def freed_memory_kept() -> Iterator[bool]:
    """While in the block, have glibc keep freed memory for reuse instead of handing it back to the OS.

    By default a freed block of a few MB at the top of the heap is given back to the OS (the trim threshold
    is twice the mmap threshold, which floats), and the next batch's array of that size faults its pages in
    afresh: on this project's virtual machines that is a page fault per 4 kB, several microseconds each. The
    streaming pass makes and frees such arrays in every batch. In the block, the mmap threshold is fixed at
    32 MB (arrays below come from the heap) and the trim threshold at 256 MB: on the 514 MB benchmark log the
    pass's minor page faults went from 290,000 to 107,000 and its system time from 2.5 to 1.8 s, at the same
    peak RSS (``docs/performance.md``). Worker processes forked in the block inherit it. On leaving, the trim
    threshold becomes 64 MB, the largest glibc itself would set (twice its largest mmap threshold), so the
    later stages keep less free memory resident; they also end with :func:`release_free_memory`. Nothing is
    changed where a ``MALLOC_*_`` variable already sets these, or on other C libraries.

    Yields:
        whether the setting is in force.
    """
    fn = None
    if not any(name in os.environ for name in _MALLOC_ENV):
        fn = _mallopt()
    ok = fn is not None and fn(_M_MMAP_THRESHOLD, 32 << 20) == 1 and fn(_M_TRIM_THRESHOLD, 256 << 20) == 1
    try:
        yield ok
    finally:
        if ok:
            fn(_M_TRIM_THRESHOLD, 64 << 20)


def release_free_memory() -> bool:
    """Return the heap's free pages to the OS (glibc's ``malloc_trim(0)``); False where that is unavailable.

    Arrow's allocator (mimalloc or jemalloc, not glibc's heap) keeps the pages of the tables' batches read and freed
    too: where pyarrow is loaded, its pool gives them back first (on the 103 MB benchmark log, 42 MB of the
    process's 271 MB after the evaluations). It frees nothing that is in use, and costs a walk of the heap: call it
    between stages, not per batch.
    """
    pa = sys.modules.get("pyarrow")
    if pa is not None:
        pa.default_memory_pool().release_unused()
    fn = _malloc_trim()
    if fn is None:
        return False
    fn(0)
    return True
