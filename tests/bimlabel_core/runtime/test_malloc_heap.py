"""bimlabel_core.runtime.malloc_heap: threads of a labelling process share two glibc malloc arenas, and the
free pages of its heap go back to the system."""

import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import ctypes, sys, threading
    from bimlabel_core.runtime.malloc_heap import limit_malloc_arenas
    applied = limit_malloc_arenas() if sys.argv[1] == "limit" else False
    def allocate():
        kept = [ctypes.create_string_buffer(1 << 16) for _ in range(64)]  # malloc, in this thread's arena
        barrier.wait()
    barrier = threading.Barrier(9)
    threads = [threading.Thread(target=allocate) for _ in range(8)]
    for t in threads:
        t.start()
    barrier.wait()
    ctypes.CDLL("libc.so.6").malloc_stats()  # one "Arena n:" block per arena, on stderr
    for t in threads:
        t.join()
    print(applied)
""")


def _arenas(mode: str) -> tuple[int, str]:
    result = subprocess.run([sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, timeout=60,
                            check=True)
    return result.stderr.count("Arena "), result.stdout.strip()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt is Linux only")
def test_eight_allocating_threads_share_two_arenas_once_limited():
    unlimited, _ = _arenas("free")
    limited, applied = _arenas("limit")
    assert applied == "True"
    assert limited <= 2 < unlimited


RELEASE = textwrap.dedent("""
    import ctypes, sys
    from bimlabel_core.runtime.malloc_heap import release_free_heap
    ctypes.CDLL("libc.so.6").mallopt(-3, 64 << 20)  # M_MMAP_THRESHOLD: 1 MB blocks come from the heap
    def resident_mb():
        return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
    blocks = [ctypes.create_string_buffer(1 << 20) for _ in range(300)]
    keep = ctypes.create_string_buffer(1 << 10)  # in use above them: free() cannot shrink the heap's top
    full = resident_mb()
    del blocks
    freed = resident_mb()
    released = release_free_heap() if sys.argv[1] == "release" else False
    print(full, freed, resident_mb(), released)
""")


def _resident(mode: str) -> list[float]:
    result = subprocess.run([sys.executable, "-c", RELEASE, mode], capture_output=True, text=True, timeout=60,
                            check=True)
    *mb, released = result.stdout.split()
    return [float(v) for v in mb] + [released == "True"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim is Linux only")
def test_memory_freed_below_a_block_in_use_goes_back_only_when_released():
    full, freed, after, released = _resident("keep")
    assert not released and freed > full - 30 and after > full - 30  # 300 MB freed, still resident
    full, freed, after, released = _resident("release")
    assert released and freed > full - 30 and after < full - 250
