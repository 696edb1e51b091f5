"""Handing freed heap memory back to the operating system during long CPU loops.

A loop that keeps a small tensor per iteration while each iteration allocates and frees large
temporaries (a forward pass, a decoded image) fragments glibc's heap: the freed space stays
resident, and the process's memory grows by far more than what it keeps (`motpose fit-roi-head`
held 3-4 times its maps, docs/EXPERIMENTS.md, 2026-12-25). `release_free_memory` asks glibc
(`malloc_trim`) to return every free page; elsewhere (another C library) it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from functools import lru_cache


@lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's malloc_trim, or None where the C library has none."""
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None


def release_free_memory() -> bool:
    """Return the C heap's free pages to the operating system; True where that was possible (glibc)."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
