"""Files written whole or not at all: a temporary name beside the file, fsync, then a rename. Standard
library only, so that the command line's start-up can use it without the labelling stack."""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import Any


def write_bytes_atomically(path: str | Path, data: bytes) -> Path:
    """Write data to a temporary file beside path, fsync it, then os.replace: a reader sees the old file
    or the new one, never a part."""
    return write_file_atomically(path, lambda tmp: tmp.write_bytes(data))


def write_file_atomically(path: str | Path, writer: Callable[[Path], Any]) -> Path:
    """Run writer(temporary path in the same folder), then rename it to path (same file system, so the
    rename is atomic). The temporary name keeps path's suffix so format-by-extension writers work."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{secrets.token_hex(6)}.tmp{path.suffix}")
    try:
        writer(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
