"""The renderers' per-camera cache (render.camera_cache): least recently used, bounded by entries and
bytes, and built outside its lock (photos in flight with different cameras build their tables at once)."""

import threading
import time

import pytest

from bimlabel_core.render.camera_cache import CameraCache


def test_entries_beyond_the_size_go_least_recently_used_first_and_are_offered_back():
    dropped = []
    cache = CameraCache(size=2, evicted=dropped.append)
    cache.get("a", lambda: "A")
    cache.get("b", lambda: "B")
    assert cache.get("a", lambda: "not built") == "A"  # now the most recently used
    cache.get("c", lambda: "C")
    assert dropped == ["B"] and len(cache) == 2 and cache.peek("b") is None and cache.peek("a") == "A"


def test_values_beyond_the_byte_bound_are_dropped_but_the_newest_is_always_kept():
    dropped = []
    cache = CameraCache(size=10, evicted=dropped.append, max_bytes=100, size_of=len)
    cache.get(1, lambda: "x" * 60)
    cache.get(2, lambda: "y" * 30)
    assert cache.bytes_kept == 90 and not dropped
    cache.get(3, lambda: "z" * 20)  # 110 > 100: the oldest goes
    assert dropped == ["x" * 60] and cache.bytes_kept == 50
    cache.get(4, lambda: "w" * 500)  # larger than the bound on its own: kept, all others dropped
    assert len(cache) == 1 and cache.peek(4) == "w" * 500
    with pytest.raises(ValueError, match="size_of"):
        CameraCache(max_bytes=10)


def test_two_keys_are_built_at_the_same_time_and_one_key_once():
    cache = CameraCache()
    calls = []
    both_in = threading.Barrier(2, timeout=10)

    def build(key):
        def make():
            calls.append(key)
            both_in.wait()  # fails (BrokenBarrierError) unless a and b build at once
            time.sleep(0.05)
            return key.upper()
        return make

    results = {}
    threads = [threading.Thread(target=lambda k=k: results.__setitem__(k, cache.get(k, build(k)))) for k in "ab"]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert results == {"a": "A", "b": "B"} and sorted(calls) == ["a", "b"]

    slow_calls = []

    def slow():
        slow_calls.append(1)
        time.sleep(0.2)
        return "C"

    waiting = [threading.Thread(target=lambda: results.__setitem__(threading.get_ident(), cache.get("c", slow)))
               for _ in range(3)]
    for thread in waiting:
        thread.start()
    for thread in waiting:
        thread.join()
    assert len(slow_calls) == 1 and [v for k, v in results.items() if k not in ("a", "b")] == ["C"] * 3


def test_a_failed_build_leaves_nothing_and_the_next_ask_builds_again():
    cache = CameraCache()

    def broken():
        raise RuntimeError("no rays")

    with pytest.raises(RuntimeError, match="no rays"):
        cache.get("a", broken)
    assert len(cache) == 0 and cache.get("a", lambda: "A") == "A"


def test_a_thread_waiting_on_a_failed_build_builds_the_value_itself():
    cache = CameraCache()
    started, results = threading.Event(), []

    def broken():
        started.set()
        time.sleep(0.1)
        raise RuntimeError("no rays")

    def ask_broken():
        with pytest.raises(RuntimeError):
            cache.get("a", broken)

    first = threading.Thread(target=ask_broken)
    first.start()
    started.wait(5)
    second = threading.Thread(target=lambda: results.append(cache.get("a", lambda: "A")))
    second.start()
    first.join()
    second.join()
    assert results == ["A"] and cache.peek("a") == "A"


def test_a_value_built_while_the_cache_is_cleared_is_handed_out_but_not_kept():
    cache = CameraCache()
    release, results = threading.Event(), []

    def slow():
        release.wait(5)
        return "A"

    thread = threading.Thread(target=lambda: results.append(cache.get("a", slow)))
    thread.start()
    time.sleep(0.05)
    cache.clear()
    release.set()
    thread.join()
    assert results == ["A"] and len(cache) == 0 and cache.peek("a") is None
