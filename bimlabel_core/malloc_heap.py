"""Two malloc arenas for a labelling process, whatever its number of threads.

glibc gives each thread that allocates an arena of its own (up to 8 per core). The photo threads
allocate and free large buffers (PNG encodings, kernel work arrays), and memory freed in one arena is
not reused by another. Labelling 16 photos of 20 MP six times over on 4 threads, in-process, the
resident memory grew by about 1.2 MB per photo with glibc's default; with two arenas it stayed flat
and ran faster. MALLOC_ARENA_MAX does the same for processes started with it (Dask workers).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

ARENAS = 2
_M_ARENA_MAX = -8
"""mallopt's parameter number (malloc.h)."""


def limit_malloc_arenas(arenas: int = ARENAS) -> bool:
    """mallopt(M_ARENA_MAX, arenas) on glibc; call before threads start. False where not applied
    (another C library or platform)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(libc.mallopt(_M_ARENA_MAX, int(arenas)))
    except (OSError, AttributeError):  # musl has no mallopt
        return False
