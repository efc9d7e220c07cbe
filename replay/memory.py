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

import ctypes
import ctypes.util
import sys
from collections.abc import Callable

_TRIM: list[Callable[[int], int] | None] = []


def _malloc_trim() -> Callable[[int], int] | None:
    if not _TRIM:
        fn = None
        if sys.platform.startswith("linux"):
            try:
                fn = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
                fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
            except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
                fn = None
        _TRIM.append(fn)
    return _TRIM[0]


def release_free_memory() -> bool:
    """Return the heap's free pages to the OS (glibc's ``malloc_trim(0)``); False where that is unavailable.

    It frees nothing that is in use, and costs a walk of the heap: call it between stages, not per batch.
    """
    fn = _malloc_trim()
    if fn is None:
        return False
    fn(0)
    return True
