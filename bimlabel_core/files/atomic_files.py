"""Files and folders written whole or not at all: built under a temporary name beside the target, then
renamed into place. Standard library only, so that the command line's start-up can use it without
the labelling stack.

Every temporary name is ``.<target name>.<random token>.tmp[<suffix>]``: unique per writer (two
processes writing one target never share a temporary), hidden, and recognised by
:func:`remove_stale_temporaries`, which a run holding its output's lock (bimlabel_core.runs.run_lock) uses
to remove what a killed run left behind.
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TEMPORARY_PATTERN = re.compile(r"^\..+\.[0-9a-f]{12}\.(tmp|old|part)(\.[^/]*)?$")
"""Names made by :func:`temporary_name`: kind ``tmp`` (a file or folder being written), ``part`` (a
download) or ``old`` (a replaced folder being removed)."""


def temporary_name(path: str | Path, kind: str = "tmp") -> Path:
    """A fresh hidden name beside `path`, keeping its suffix (format-by-extension writers work)."""
    path = Path(path)
    suffix = path.suffix if path.suffix and len(path.suffix) <= 8 else ""
    return path.with_name(f".{path.name}.{secrets.token_hex(6)}.{kind}{suffix}")


def write_bytes_atomically(path: str | Path, data: bytes) -> Path:
    """Write data to a temporary file beside path, fsync it, then os.replace: a reader sees the old file
    or the new one, never a part."""
    return write_file_atomically(path, lambda tmp: tmp.write_bytes(data))


def write_file_atomically(path: str | Path, writer: Callable[[Path], Any]) -> Path:
    """Run writer(temporary path in the same folder), fsync, then rename it to path (same file system,
    so the rename is atomic). The temporary is removed when the writer fails."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        writer(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_folder_atomically(folder: str | Path, writer: Callable[[Path], Any]) -> Path:
    """Run writer(temporary folder beside `folder`), then put it in place of `folder` with renames only:
    a reader sees the old folder or the new one, never a part. An existing `folder` is first renamed
    away (to a ``.old`` name), then removed; when another writer puts the same folder in place at the
    same moment, the last rename wins and both are whole."""
    folder = Path(folder)
    with temporary_folder_beside(folder) as tmp:
        writer(tmp)
        replace_folder(tmp, folder)
    return folder


@contextmanager
def temporary_folder_beside(path: str | Path) -> Iterator[Path]:
    """A new, empty temporary folder beside `path` (on its file system, so that a rename can put it in
    place; the parent is created when missing), removed on leaving unless it was renamed away."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    tmp.mkdir()
    try:
        yield tmp
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def replace_folder(new: str | Path, final: str | Path) -> None:
    """Rename the folder `new` to `final`, replacing what is there (renames only; the old folder is
    removed afterwards)."""
    new, final = Path(new), Path(final)
    last: OSError | None = None
    for _ in range(16):
        try:
            os.rename(new, final)  # succeeds at once when final is absent (or an empty folder)
            return
        except OSError as exc:
            # a folder (or a link) is in the way, put there by another writer and perhaps moved away
            # again since: move it aside and try again; anything else (no `new`, a file at `final`) is
            # an error
            if not (exc.errno in (errno.ENOTEMPTY, errno.EEXIST)
                    or (exc.errno == errno.ENOTDIR and final.is_symlink())):
                raise
            last = exc
        old = temporary_name(final, "old")
        try:
            os.rename(final, old)
        except FileNotFoundError:  # another writer moved it away first: try again
            continue
        if old.is_symlink():
            old.unlink()
        else:
            shutil.rmtree(old, ignore_errors=True)
    raise OSError(f"{final}: could not be replaced (another process keeps writing it): {last}")


def remove_stale_temporaries(folder: str | Path) -> list[Path]:
    """Remove the temporaries (:data:`TEMPORARY_PATTERN`) directly in `folder`; the removed paths.
    Only safe while no other writer is at work there (the caller holds the output's lock)."""
    folder = Path(folder)
    removed = []
    try:
        entries = list(os.scandir(folder))
    except FileNotFoundError:
        return removed
    for entry in entries:
        if TEMPORARY_PATTERN.match(entry.name):
            path = Path(entry.path)
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
    return removed
