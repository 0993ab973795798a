"""The numba decorator of the evaluation kernels: compiled once, cached on disk where possible.

``numba.njit(cache=True)`` raises at decoration, i.e. on import, when numba finds no writable
cache directory (a read-only install with no writable home or ``NUMBA_CACHE_DIR``). The kernels
are then compiled without a disk cache: the same code, compiled again on the first call in each
process.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba

__all__ = ["kernel"]


def kernel(**options: Any) -> Callable[[Callable], Callable]:
    """``numba.njit(cache=True, **options)``, or ``numba.njit(**options)`` where numba cannot
    cache."""

    def decorate(function: Callable) -> Callable:
        try:
            return numba.njit(cache=True, **options)(function)
        except RuntimeError as error:  # numba: "cannot cache function ...: no locator available"
            if "cannot cache" not in str(error):
                raise
            return numba.njit(**options)(function)

    return decorate
