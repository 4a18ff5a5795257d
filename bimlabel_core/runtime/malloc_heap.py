"""glibc malloc of a labelling process: two arenas whatever its threads, and freed memory given back.

glibc gives each thread that allocates an arena of its own (up to 8 per core). The photo threads
allocate and free large buffers (PNG encodings, kernel work arrays), and memory freed in one arena is
not reused by another, so with one arena per thread the resident memory grows with every photo. With
two arenas it stays flat, and allocation is no slower. MALLOC_ARENA_MAX does the same for processes
started with it (Dask workers).

Within an arena, a buffer freed below one still in use stays resident: free() only gives back the
heap's top. When photos in flight happen to peak together, the heap grows and stays grown.
release_free_heap, called after each photo, gives back the free pages wherever they lie, so the
resident memory follows what the photos in flight hold.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

ARENAS = 2
_M_ARENA_MAX = -8
"""mallopt's parameter number (malloc.h)."""


@functools.cache
def _glibc():
    """The C library when it is glibc (mallopt and malloc_trim), else None (musl, macOS, Windows)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt, libc.malloc_trim  # noqa: B018  (AttributeError where missing)
    except (OSError, AttributeError):
        return None
    return libc


def limit_malloc_arenas(arenas: int = ARENAS) -> bool:
    """mallopt(M_ARENA_MAX, arenas) on glibc; call before threads start. False where not applied
    (another C library or platform)."""
    libc = _glibc()
    return bool(libc.mallopt(_M_ARENA_MAX, int(arenas))) if libc is not None else False


def release_free_heap() -> bool:
    """malloc_trim(0): give the free pages of every arena back to the system, wherever they lie in
    the heap. True when some memory was released (False where glibc is absent)."""
    libc = _glibc()
    return bool(libc.malloc_trim(0)) if libc is not None else False
