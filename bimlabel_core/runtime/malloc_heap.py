"""glibc malloc of a labelling process: two arenas whatever its threads, and freed memory given back.

glibc gives each thread that allocates an arena of its own (up to 8 per core). The photo threads
allocate and free large buffers (PNG encodings, kernel work arrays), and memory freed in one arena is
not reused by another. Labelling 16 photos of 20 MP six times over on 4 threads, in-process, the
resident memory grew by about 1.2 MB per photo with glibc's default; with two arenas it stayed flat
and ran faster. MALLOC_ARENA_MAX does the same for processes started with it (Dask workers).

Within an arena, a buffer freed below one still in use stays resident: free() only gives back the
heap's top. When photos in flight happen to peak together, the heap grows and stays grown. The
command line labelling 260 photos of 20 MP (4 batch threads, SMB fetches): resident memory after the
first photos 1,300 MB with free() alone, 1,170 to 1,220 MB with release_free_heap after each photo,
at the same wall time.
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
