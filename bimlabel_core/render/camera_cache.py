"""Per-camera work a renderer keeps between photos: a small least-recently-used cache, safe across threads."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any

CAMERAS_KEPT = 4
"""Entries each cache keeps (a 20 MP distorted camera's ray tables take about 450 MB)."""


class CameraCache:
    """key -> value built once by `build` and kept while among the CAMERAS_KEPT most recently used."""

    def __init__(self, size: int = CAMERAS_KEPT, evicted: Callable[[Any], None] | None = None):
        """evicted: called with each value the cache drops (to reuse its memory), not on clear()."""
        self.size = size
        self.evicted = evicted
        self._entries: OrderedDict = OrderedDict()
        self._lock = threading.RLock()

    def get(self, key: Hashable, build: Callable[[], Any]) -> Any:
        with self._lock:
            if key in self._entries:
                self._entries.move_to_end(key)
                return self._entries[key]
            value = self._entries[key] = build()
            while len(self._entries) > self.size:
                _, dropped = self._entries.popitem(last=False)
                if self.evicted is not None:
                    self.evicted(dropped)
            return value

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)
