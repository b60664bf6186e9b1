"""Compiled loops: a function numba compiles (nopython, cached on disk, releasing the GIL so
`rays.parallel_map` threads run it at once) the first time it is called, so a bake that never needs it
never imports numba."""
from __future__ import annotations

import functools
import threading
from typing import Callable, TypeVar

F = TypeVar("F", bound=Callable)
_LOCK = threading.Lock()


def compiled(fn: F) -> F:
    """`fn` (plain loops over numpy arrays) compiled by numba on first call."""
    jit = None

    @functools.wraps(fn)
    def call(*args):
        nonlocal jit
        if jit is None:
            with _LOCK:
                if jit is None:
                    import numba
                    jit = numba.njit(cache=True, nogil=True)(fn)
        return jit(*args)

    return call  # type: ignore[return-value]
