"""Copying one remote file to a local path in chunks: the bytes counted against the listed size, a stop
honoured between chunks."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from bimlabel_core.storage.errors import _SizeMismatch, _Stopped, local_io

CHUNK_BYTES = 1 << 20
"""Bytes read from the storage at a time."""


def copy_in_chunks(fs: Any, remote: str, local: Path, size: int, stop: threading.Event,
                   chunk_bytes: int = CHUNK_BYTES, digest: Any = None) -> None:
    """Copy the remote file to `local` in chunks (feeding `digest` when given); _SizeMismatch unless
    exactly `size` bytes arrive, _Stopped when `stop` is set."""
    written = 0
    with fs.open(remote, "rb") as source, local_io(local.open, "wb") as sink:
        while chunk := source.read(chunk_bytes):
            if stop.is_set():
                raise _Stopped()
            local_io(sink.write, chunk)
            if digest is not None:
                digest.update(chunk)
            written += len(chunk)
    if written != size:
        raise _SizeMismatch(f"received {written} bytes, the listing said {size}")
