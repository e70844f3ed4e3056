"""How the runtime compiles a kernel: numba's nopython mode, the GIL released, and numba's
on-disk cache wherever one can be written.

numba compiles a kernel on its first call and, with its cache, writes the machine code beside
the module (``runtime/__pycache__/*.nbi`` and ``*.nbc``, keyed by the source's contents); a
package folder that is read-only sends it to the user's cache instead
(``~/.cache/numba/<folder>_<hash>/``), and ``NUMBA_CACHE_DIR`` overrides both. So only the first
process of an install compiles (``scatterdet warmup`` does it ahead: ``runtime.warmup``).
Where neither place is writable numba refuses ``cache=True`` at import time ("cannot cache
function ...: no locator available"); :func:`kernel` then compiles without the cache, with a
RuntimeWarning that says so, instead of failing the import. Torch-free.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numba

__all__ = ["KERNELS", "inline", "kernel"]

KERNELS: list[Any] = []
"""The dispatcher of every kernel compiled through :func:`kernel`, in definition order (those
of the modules imported so far)."""


_uncached: list[str] = []
"""The kernels compiled without the cache (the warning is given for the first)."""


def kernel(fn: Callable[..., Any]) -> Any:
    """``numba.njit(cache=True, nogil=True)(fn)``, or without ``cache`` where numba finds no
    writable cache folder for ``fn``'s file. Returns the dispatcher (callable like ``fn``)."""
    try:
        dispatcher = numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError as exc:
        if "cannot cache" not in str(exc):
            raise
        if not _uncached:
            warnings.warn(f"numba cannot cache the runtime's kernels ({exc}): they compile in "
                          "every process on first use (half a minute in all). Make the "
                          "package's __pycache__ or ~/.cache/numba writable, or set "
                          "NUMBA_CACHE_DIR to a writable folder", RuntimeWarning, stacklevel=2)
        _uncached.append(f"{fn.__module__}.{fn.__qualname__}")
        dispatcher = numba.njit(nogil=True)(fn)
    KERNELS.append(dispatcher)
    return dispatcher


def inline(fn: Callable[..., Any]) -> Any:
    """A helper of kernels, compiled into each kernel that calls it
    (``numba.njit(inline="always")``): put it in the callers' module, since numba's cache of a
    kernel is keyed by its own file and would not see a change to a helper elsewhere."""
    return numba.njit(inline="always", nogil=True)(fn)
