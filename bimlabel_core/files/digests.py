"""Content digests: the SHA-256 keys of every cache (files by content, small records by value)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from pathlib import Path

CACHE_VERSION = "1"
"""Bump when a cached format or the computation behind it changes."""


def file_digest(paths: Iterable[str | Path], extra: str = "") -> str:
    """SHA-256 over the contents of the files, in order, and an extra settings string."""
    digest = hashlib.sha256(CACHE_VERSION.encode())
    for path in paths:
        digest.update(Path(path).name.encode() + b"\0")
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                digest.update(block)
    digest.update(extra.encode())
    return digest.hexdigest()


def digest_of(value) -> str:
    """SHA-256 of a JSON-serialisable value (keys sorted), for cache keys of small records."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256((CACHE_VERSION + text).encode()).hexdigest()

