"""Per-camera work a renderer keeps between photos: a small least-recently-used cache, safe across threads.

A value is built outside the cache's lock, so that photos in flight with different cameras build their
tables at the same time; a thread asking for a key another thread is building waits for that build
rather than doing it twice.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

CAMERAS_KEPT = 4
"""Entries each cache keeps at most."""


class CameraCache:
    """key -> value built once by `build` and kept while among the `size` most recently used and, when
    max_bytes is given, while the kept values' size_of(value) total at most max_bytes (the newest value
    is always kept, however large)."""

    def __init__(self, size: int = CAMERAS_KEPT, evicted: Callable[[Any], None] | None = None,
                 max_bytes: int | None = None, size_of: Callable[[Any], int] | None = None):
        """evicted: called with each value the cache drops (to reuse its memory), not on clear()."""
        if max_bytes is not None and size_of is None:
            raise ValueError("CameraCache: max_bytes needs size_of")
        self.size, self.evicted, self.max_bytes, self.size_of = size, evicted, max_bytes, size_of
        self._entries: OrderedDict = OrderedDict()
        self._bytes: dict[Hashable, int] = {}
        self._building: dict[Hashable, threading.Event] = {}
        self._generation = 0  # clear() counts up: a build begun before it is not kept
        self._lock = threading.Lock()

    def get(self, key: Hashable, build: Callable[[], Any]) -> Any:
        while True:
            with self._lock:
                if key in self._entries:
                    self._entries.move_to_end(key)
                    return self._entries[key]
                building = self._building.get(key)
                if building is None:
                    done = self._building[key] = threading.Event()
                    generation = self._generation
                    break
            building.wait()  # then take its value, or build it here if that build failed
        try:
            value = build()
            size = self.size_of(value) if self.size_of is not None else 0
        except BaseException:
            with self._lock:
                self._building.pop(key, None)
            done.set()
            raise
        dropped = []
        with self._lock:
            if self._building.get(key) is done:
                del self._building[key]
            if generation != self._generation:  # cleared while building: hand it out, keep nothing
                done.set()
                return value
            self._entries[key] = value
            self._bytes[key] = size
            while len(self._entries) > 1 and (len(self._entries) > self.size or (
                    self.max_bytes is not None and sum(self._bytes.values()) > self.max_bytes)):
                old, value_dropped = self._entries.popitem(last=False)
                del self._bytes[old]
                dropped.append(value_dropped)
        done.set()
        if self.evicted is not None:
            for old_value in dropped:
                self.evicted(old_value)
        return value

    def peek(self, key: Hashable) -> Any | None:
        """The value kept for key (now the most recently used), or None; builds nothing."""
        with self._lock:
            if key not in self._entries:
                return None
            self._entries.move_to_end(key)
            return self._entries[key]

    def clear(self) -> None:
        """Drop every value (not offered back); a build under way is handed to its askers, not kept."""
        with self._lock:
            self._entries.clear()
            self._bytes.clear()
            self._building.clear()
            self._generation += 1

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    @property
    def bytes_kept(self) -> int:
        """The kept values' total size_of (0 without size_of)."""
        with self._lock:
            return sum(self._bytes.values())
