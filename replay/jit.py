"""The machinery of the optional compiled kernels (numba): the switch, lazy compilation, and helpers that the
kernels of several stages share.

numba is an optional extra (``pip install uqreplay[fast]``). Each stage keeps its kernels beside its pure-numpy
reference (``replay.frenet._kernels``, ``replay.align._kernels``, ``replay.metrics._kernels``); both paths give
the same numbers, which the tests check. Set ``UQREPLAY_NUMBA=0`` to force the numpy path (the tests toggle
:func:`set_enabled`).

Importing numba costs ~0.25 s and ~100 MB of resident memory (LLVM), and loading the cached kernels ~0.45 s,
once per process; so numba is imported only when a kernel first runs. The kernels compile on first use and are
cached on disk (numba's ``cache=True``): only the first run in a fresh environment pays the compilation (a few
seconds).

A kernel module marks its kernels with :func:`kernel` and the helpers they call with :func:`inline`. On the
first call of any kernel, every helper becomes a numba function (inlined into its callers) in every kernel
module's namespace, including the modules that imported it from another: numba resolves a kernel's globals when
it compiles it.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable

# numba is imported only when a kernel first runs: importing it costs ~0.25 s and ~100 MB of resident LLVM,
# which a run on the numpy path (numba absent or disabled) should not pay.
HAVE_NUMBA = importlib.util.find_spec("numba") is not None
"""Whether numba is importable in this environment."""

_enabled = HAVE_NUMBA and os.environ.get("UQREPLAY_NUMBA", "1").strip().lower() not in ("0", "false", "no", "off")

_HELPERS: dict[int, Callable] = {}  # id -> every function marked with @inline, in any kernel module
_COMPILED_HELPERS: dict[int, Callable] = {}  # id of the Python helper -> its numba dispatcher
_MODULES: dict[str, dict] = {}  # module name -> namespace, for every module that defines kernels or helpers
_KERNELS: list[Lazy] = []
_INTRINSICS: dict[int, tuple[Callable, str]] = {}  # id -> (the Python stand-in, the dotted name of numba's intrinsic)


def enabled() -> bool:
    """True when the compiled kernels are used (numba present and not disabled)."""
    return _enabled


def set_enabled(on: bool) -> bool:
    """Turn the compiled kernels on or off (for tests and benchmarks); returns the previous state.

    Raises:
        RuntimeError: when asked to turn them on without numba installed.
    """
    global _enabled
    if on and not HAVE_NUMBA:
        raise RuntimeError("numba is not installed; install the 'fast' extra (pip install numba) to use the kernels")
    prev = _enabled
    _enabled = bool(on)
    return prev


def _compile_helpers(numba) -> None:  # noqa: ANN001 - the numba module, imported by the caller
    """Every helper becomes a numba function in each kernel module's namespace (where a name still holds the
    Python function, its own or one imported from another kernel module), and every stand-in of a numba intrinsic
    (:func:`intrinsic`) the intrinsic."""
    import importlib  # noqa: PLC0415

    for namespace in _MODULES.values():
        for name, obj in list(namespace.items()):
            if id(obj) in _INTRINSICS and _INTRINSICS[id(obj)][0] is obj:
                module, attr = _INTRINSICS[id(obj)][1].rsplit(".", 1)
                namespace[name] = getattr(importlib.import_module(module), attr)
            elif _HELPERS.get(id(obj)) is obj:
                if id(obj) not in _COMPILED_HELPERS:
                    _COMPILED_HELPERS[id(obj)] = numba.njit(cache=True, inline="always", error_model="numpy")(obj)
                namespace[name] = _COMPILED_HELPERS[id(obj)]


class Lazy:
    """A kernel compiled with numba on its first call (from numba's on-disk cache after the first run)."""

    def __init__(self, fn) -> None:  # noqa: ANN001
        self.py_func = fn
        self.__name__ = fn.__name__
        self._compiled = None

    def __call__(self, *args):  # noqa: ANN002, ANN204
        if self._compiled is None:
            import numba  # noqa: PLC0415 - deliberately lazy, see above

            _compile_helpers(numba)
            self._compiled = numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(self.py_func)
            try:
                return self._compiled(*args)
            except (ImportError, EOFError, OSError) as exc:
                # numba's on-disk cache can be unreadable (written concurrently by another process, or from
                # another build: seen as "No module named '<dynamic>'"). Compile afresh, without the cache.
                import warnings  # noqa: PLC0415

                warnings.warn(f"uqreplay: numba cache unusable ({type(exc).__name__}: {exc}); compiling without it",
                              RuntimeWarning, stacklevel=2)
                self._compiled = numba.njit(cache=False, nogil=True, fastmath=False, error_model="numpy")(self.py_func)
        return self._compiled(*args)


def kernel(fn):  # noqa: ANN001, ANN201 - decorator: a kernel, compiled on its first call
    _MODULES[fn.__module__] = fn.__globals__
    lazy = Lazy(fn)
    _KERNELS.append(lazy)
    return lazy


def inline(fn):  # noqa: ANN001, ANN201 - decorator: a helper of kernels (plain Python until compiled)
    _MODULES[fn.__module__] = fn.__globals__
    _HELPERS[id(fn)] = fn
    return fn


def intrinsic(dotted: str) -> Callable[[Callable], Callable]:
    """Decorator: a Python function that kernels call, replaced by numba's intrinsic ``dotted`` (a module path and
    a name, e.g. ``numba.cpython.unsafe.numbers.trailing_zeros``) when the kernels compile; the Python function gives
    its values on the numpy path and documents them."""

    def mark(fn):  # noqa: ANN001, ANN202
        _MODULES[fn.__module__] = fn.__globals__
        _INTRINSICS[id(fn)] = (fn, dotted)
        return fn

    return mark


def loaded() -> list[str]:
    """The names of the kernels compiled or loaded from numba's cache in this process so far."""
    return [k.__name__ for k in _KERNELS if k._compiled is not None]


# ----------------------------------------------------------------------------------------------------------
# Helpers shared by the kernels of several stages: searches in sorted arrays
# ----------------------------------------------------------------------------------------------------------


@inline
def _search(a, lo, hi, v, right):  # noqa: ANN001, ANN202
    """np.searchsorted(a[lo:hi], v, side) + lo (a sorted; 'left' if not right)."""
    while lo < hi:
        mid = (lo + hi) >> 1
        if a[mid] < v or (right and a[mid] == v):
            lo = mid + 1
        else:
            hi = mid
    return lo

@inline
def _before(a, i, v, right):  # noqa: ANN001, ANN202
    """Whether ``a[i]`` lies before the insertion point of ``v`` (np.searchsorted's side)."""
    return a[i] < v or (right and a[i] == v)

@inline
def _search_from(a, lo, hi, v, right, g):  # noqa: ANN001, ANN202
    """:func:`_search` by galloping from the guess ``g``: steps 1, 2, 4, ... towards the answer, then a binary
    search within the last step (consecutive points of a path move little; a new path jumps back)."""
    g = min(max(g, lo), hi)
    if g < hi and _before(a, g, v, right):  # the answer is in (g, hi]
        b_lo = g + 1
        step = 1
        while True:
            nxt = g + step
            if nxt >= hi or not _before(a, nxt, v, right):
                return _search(a, b_lo, min(nxt, hi), v, right)
            b_lo = nxt + 1
            g = nxt
            step *= 2
    b_hi = g  # the answer is in [lo, g]
    step = 1
    while True:
        nxt = g - step
        if nxt < lo or _before(a, nxt, v, right):
            return _search(a, max(nxt + 1, lo), b_hi, v, right)
        b_hi = nxt
        g = nxt
        step *= 2
