"""Run independent jobs on forked worker processes, the first in this process, with progress and clean stops.

The streaming pass is bound by Python (the GIL) as much as by numpy, so a second core helps only through a
second process. Workers are forked: they inherit what the parent has read (the map, the tags, the spilled
tracks' file descriptor) without pickling it. Job 0 runs in the calling process meanwhile. A job's exception
is raised in the caller (the first failing job's, in job order); any error or interrupt in the caller
terminates the workers, so no process outlives the call. Workers ignore SIGINT (Ctrl-C is the parent's to
handle) and die on SIGTERM.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
from collections.abc import Callable
from typing import Any, TypeVar

R = TypeVar("R")

# What the forked workers run: set just before the fork, read in the child (never pickled).
_JOB: list[Callable[[int, Callable[[int], None]], Any]] = []
_PROGRESS: list[Any] = []


def default_workers() -> int:
    """Worker processes by default: the machine's cores, at most 4."""
    return max(1, min(4, os.cpu_count() or 1))


def can_fork() -> bool:
    """True where worker processes are forked: Linux. (Windows cannot fork; on macOS forking a process that
    has loaded system frameworks can crash, so there the pass runs in one process.)"""
    return sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods()


def _init_worker() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _run_job(i: int) -> Any:
    q = _PROGRESS[0]
    return _JOB[0](i, q.put)


def run_jobs(
    job: Callable[[int, Callable[[int], None]], R],
    n: int,
    progress: Callable[[int], None] | None = None,
) -> list[R]:
    """``[job(0, report), ..., job(n - 1, report)]``, jobs 1.. on forked workers and job 0 here.

    Args:
        job: called as ``job(i, report)``; ``report(k)`` adds ``k`` to the progress (from any process).
        n: number of jobs.
        progress: called in this process with each progress increment.
    """
    if n <= 1 or not can_fork():
        return [job(i, progress or (lambda k: None)) for i in range(n)]
    ctx = mp.get_context("fork")
    q = ctx.SimpleQueue()
    _JOB[:] = [job]
    _PROGRESS[:] = [q]
    pool = ctx.Pool(processes=n - 1, initializer=_init_worker)
    _JOB.clear()
    _PROGRESS.clear()
    ok = False
    try:
        pending = [pool.apply_async(_run_job, (i,)) for i in range(1, n)]
        pool.close()

        def drain() -> None:
            while not q.empty():
                k = q.get()
                if progress is not None:
                    progress(k)

        def here(k: int) -> None:
            if progress is not None:
                progress(k)
            drain()

        first = job(0, here)
        results: list[R] = [first]
        for p in pending:
            while True:
                try:
                    results.append(p.get(timeout=0.2))
                    break
                except mp.TimeoutError:
                    drain()
        drain()
        ok = True
        return results
    finally:
        if ok:
            pool.join()
        else:
            pool.terminate()
            pool.join()

