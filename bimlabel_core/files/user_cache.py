"""A cache folder shared by every run of a user: where it lies, entries published whole, their locks, their
use records and least-recently-used eviction. Standard library only (platformdirs once, to find the folder).

Location (:func:`user_cache_folder`): an explicit folder (the site file's ``[cache] folder``), else
``$BIMLABEL_CACHE_DIR``, else the platform's user cache folder, ``platformdirs.user_cache_dir("bimlabel")``
(on Linux ``$XDG_CACHE_HOME/bimlabel``, else ``~/.cache/bimlabel``). Each kind of entry has a folder of
its own below it (the models: ``models/``, bimlabel_core.bim.model_cache).

An entry is a folder ``<kind folder>/<key>/`` whose key names its content. It is published whole
(:func:`publish_entry`): written under a temporary name beside it, then renamed; a rename onto an existing
entry fails, so of two processes writing one key at once the first wins and the second drops its copy
(the same content). Readers never see a part.

Beside each entry lies its lock file ``<key>.lock``. A process using an entry holds a shared
``fcntl.flock`` on it (:func:`lease_entry`) from before it looks for the entry until it is done with
the entry's files; each lease records the use as the entry folder's mtime. After publishing an entry,
the writer calls :func:`evict`: while the folder's entries hold more than the size limit, it removes
the least recently used, never the one just written and never one in use, because it takes each
entry's lock exclusively without waiting and skips an entry it cannot lock. A lease that waited on a
lock file an eviction then removed locks the new file instead (the inode is compared after locking).
Without fcntl (not POSIX) the locks are skipped and an entry used in the last UNLOCKED_IN_USE_S counts as
in use.
"""

from __future__ import annotations

import errno
import os
import shutil
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bimlabel_core.files.atomic_files import TEMPORARY_PATTERN, temporary_folder_beside, temporary_name

try:
    import fcntl
except ImportError:  # not POSIX: entries are used and evicted without locks
    fcntl = None  # type: ignore[assignment]

APP_NAME = "bimlabel"
"""The application's name in the platform's user cache folder."""
CACHE_ENV = "BIMLABEL_CACHE_DIR"
"""Environment variable naming the user cache folder (below the site file's [cache] folder, above the
platform's default)."""
LOCK_SUFFIX = ".lock"
"""An entry's lock file: its folder's name plus this, beside it."""
EVICTION_LOCK = ".eviction.lock"
"""Lock file of a kind folder: one eviction at a time there."""
STALE_TEMPORARY_S = 6 * 3600
"""An eviction removes a writer's temporary folder untouched this long, s (its writer was killed)."""
UNLOCKED_IN_USE_S = 24 * 3600
"""Without fcntl, an entry used this recently counts as in use (eviction keeps it), s."""


def user_cache_folder(folder: str | os.PathLike[str] | None = None) -> Path:
    """The user cache folder, absolute: `folder` when given (the site file's), else $BIMLABEL_CACHE_DIR,
    else ``platformdirs.user_cache_dir("bimlabel")`` (which honours XDG_CACHE_HOME)."""
    if folder is not None:
        return Path(folder).expanduser().absolute()
    from_env = os.environ.get(CACHE_ENV, "").strip()
    if from_env:
        return Path(from_env).expanduser().absolute()
    import platformdirs  # only where the default is wanted

    return Path(platformdirs.user_cache_dir(APP_NAME)).absolute()


def lock_path(entry: str | os.PathLike[str]) -> Path:
    """The lock file of an entry (beside it, so that it outlives the entry's removal while locked)."""
    entry = Path(entry)
    return entry.with_name(entry.name + LOCK_SUFFIX)


class EntryLease:
    """A shared lock on an entry's lock file: while it is held, no eviction removes the entry. A context
    manager; :meth:`release` (or the process's end) drops it."""

    def __init__(self, entry: Path, fd: int | None) -> None:
        self.entry = entry
        """The entry folder (it may not exist yet: a lease is taken before looking for it)."""
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the file drops its flock
            self._fd = None

    def __enter__(self) -> EntryLease:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.release()


def lease_entry(entry: str | os.PathLike[str]) -> EntryLease:
    """Hold `entry` in use: a shared lock on its lock file (created when missing; waits only while an
    eviction is removing the entry), and its use recorded when it exists. Take it before looking for
    the entry, so that looking, writing and reading happen under one lease."""
    entry = Path(entry)
    entry.parent.mkdir(parents=True, exist_ok=True)
    fd = _locked(lock_path(entry), shared=True, wait=True)
    record_use(entry)
    return EntryLease(entry, fd)


_HELD: dict[Path, EntryLease] = {}
"""Entries this process keeps in use until it ends (hold_entry): one lease per entry."""
_HELD_GUARD = threading.Lock()


def hold_entry(entry: str | os.PathLike[str]) -> None:
    """Keep `entry` in use until :func:`release_held_entries` or the end of the process (the kernel drops
    the lock then, however the process ends): for a run whose later steps, in this process or in worker
    processes it waits for, read the entry's files."""
    entry = Path(entry).absolute()
    with _HELD_GUARD:
        if entry in _HELD:
            record_use(entry)
        else:
            _HELD[entry] = lease_entry(entry)


def release_held_entries() -> None:
    """Drop every lease of :func:`hold_entry` (the entries may be evicted again)."""
    with _HELD_GUARD:
        for lease in _HELD.values():
            lease.release()
        _HELD.clear()


def record_use(entry: str | os.PathLike[str]) -> None:
    """Record a use of `entry`: its folder's mtime becomes now (nothing when it does not exist, or
    belongs to another user)."""
    try:
        os.utime(entry)
    except (FileNotFoundError, PermissionError):
        pass


def publish_entry(entry: str | os.PathLike[str], writer: Callable[[Path], Any]) -> bool:
    """Write `entry` whole: ``writer(temporary folder beside it)``, then rename that into place. False when
    another process published it first: its entry stays, this copy is dropped."""
    entry = Path(entry)
    with temporary_folder_beside(entry) as tmp:
        writer(tmp)
        try:
            os.rename(tmp, entry)  # fails when the entry exists (a folder that is not empty)
        except OSError as exc:
            if exc.errno in (errno.EEXIST, errno.ENOTEMPTY) and entry.is_dir():
                return False
            raise
        return True


@dataclass(frozen=True)
class CacheEntry:
    """One published entry of a kind folder."""

    path: Path
    """The entry folder."""
    size_bytes: int
    """Bytes of its files."""
    last_used_ns: int
    """Its last recorded use (the folder's mtime), ns since the epoch."""


def list_entries(folder: str | os.PathLike[str]) -> list[CacheEntry]:
    """The published entries of a kind folder, least recently used first (temporaries and lock files
    left out)."""
    entries = []
    try:
        found = list(os.scandir(folder))
    except FileNotFoundError:
        return []
    for item in found:
        if item.name.startswith(".") or not item.is_dir(follow_symlinks=False):
            continue
        try:
            entries.append(CacheEntry(Path(item.path), _tree_size(item.path), item.stat().st_mtime_ns))
        except FileNotFoundError:  # removed meanwhile
            continue
    return sorted(entries, key=lambda e: (e.last_used_ns, e.path.name))


def evict(folder: str | os.PathLike[str], size_limit_bytes: int,
          keep: Iterable[str | os.PathLike[str]] = ()) -> list[Path]:
    """Remove the least recently used entries of a kind folder until its entries hold at most
    size_limit_bytes, never one of `keep` nor one in use (leased by any process, this one included).
    Also removes what killed processes left: temporaries older than STALE_TEMPORARY_S and lock files
    of entries no longer there. One eviction at a time per folder. Returns the entries removed."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    kept = {Path(path).name for path in keep}
    guard = _locked(folder / EVICTION_LOCK, shared=False, wait=True)
    try:
        _remove_leftovers(folder)
        entries = list_entries(folder)
        total = sum(entry.size_bytes for entry in entries)
        removed = []
        for entry in entries:
            if total <= size_limit_bytes:
                break
            if entry.path.name not in kept and _remove_unused(entry):
                total -= entry.size_bytes
                removed.append(entry.path)
        return removed
    finally:
        if guard is not None:
            os.close(guard)


def _remove_unused(entry: CacheEntry) -> bool:
    """Remove `entry` unless it is in use or was used since it was listed; whether it was removed.
    The folder is renamed away under the entry's exclusive lock (it vanishes at once), then deleted."""
    lock = lock_path(entry.path)
    fd = _locked(lock, shared=False, wait=False)
    if fd is None and fcntl is not None:
        return False
    try:
        if fcntl is None and time.time_ns() - entry.last_used_ns < UNLOCKED_IN_USE_S * 1_000_000_000:
            return False
        try:
            if os.stat(entry.path).st_mtime_ns != entry.last_used_ns:
                return False
        except FileNotFoundError:
            return False
        old = temporary_name(entry.path, "old")
        os.rename(entry.path, old)
        lock.unlink(missing_ok=True)  # a lease waiting on it sees the file gone and locks a new one
    finally:
        if fd is not None:
            os.close(fd)
    shutil.rmtree(old, ignore_errors=True)
    return True


def _remove_leftovers(folder: Path) -> None:
    """With the eviction lock held: the ``.old`` folders of killed evictions, writers' temporaries older
    than STALE_TEMPORARY_S, and lock files whose entry is gone and which nobody holds."""
    now = time.time()
    for item in list(os.scandir(folder)):
        path = Path(item.path)
        match = TEMPORARY_PATTERN.match(item.name)
        try:
            if match and (match.group(1) == "old" or now - item.stat().st_mtime > STALE_TEMPORARY_S):
                if item.is_dir(follow_symlinks=False):
                    shutil.rmtree(path, ignore_errors=True)
                else:
                    path.unlink(missing_ok=True)
            elif item.name.endswith(LOCK_SUFFIX) and item.name != EVICTION_LOCK:
                entry = path.with_name(item.name[:-len(LOCK_SUFFIX)])
                if not entry.exists() and fcntl is not None:
                    fd = _locked(path, shared=False, wait=False)
                    if fd is not None:
                        try:
                            if not entry.exists():
                                path.unlink(missing_ok=True)
                        finally:
                            os.close(fd)
        except FileNotFoundError:  # removed meanwhile
            continue


def _tree_size(path: str | os.PathLike[str]) -> int:
    """Bytes of the files below `path` (their apparent sizes)."""
    total = 0
    for root, _, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except FileNotFoundError:
                continue
    return total


def _locked(path: Path, shared: bool, wait: bool) -> int | None:
    """A descriptor of `path` (created when missing) holding a shared or exclusive flock; None when
    another holds a conflicting lock and `wait` is false. Without fcntl: the descriptor, unlocked."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        if fcntl is None:
            return fd
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        try:
            current = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            current = False
        if current:
            return fd
        os.close(fd)  # an eviction removed this lock file while we waited: lock the one there now
