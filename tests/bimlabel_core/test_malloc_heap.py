"""limit_malloc_arenas: threads of a labelling process share two glibc malloc arenas."""

import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import ctypes, sys, threading
    from flows.malloc_arenas import limit_malloc_arenas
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
