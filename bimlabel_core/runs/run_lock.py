"""One run at a time per output folder: an exclusive lock on ``OUT/<site>/.bimlabel.lock``.

The lock is an ``fcntl.flock`` on the file, so the kernel releases it when its holder exits, however
it exits (a killed run never leaves a stale lock behind). While it holds the lock, a run writes who
it is into the file (pid, host, start time, command), so a second run can say whom it waits for.
Taking the lock also removes the temporaries a killed run left in the output's folders
(bimlabel_core.files.atomic_files.remove_stale_temporaries): with the lock held, no other writer is there.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from bimlabel_core.files.atomic_files import TEMPORARY_PATTERN, remove_stale_temporaries

LOCK_FILE = ".bimlabel.lock"
POLL_S = 0.5
"""How often a waiting run tries the lock again, s."""


class OutputBusy(ValueError):
    """Another run holds the output's lock (and this one was not to wait, or waited too long)."""


def describe_holder(lock_path: Path) -> str:
    """Who holds the lock, as its holder wrote it (one line; 'another run' when unreadable)."""
    try:
        holder = json.loads(lock_path.read_text())
        return (f"pid {holder['pid']} on {holder['host']}, started {holder['started']}"
                f" ({holder['command']})")
    except (OSError, ValueError, KeyError, TypeError):
        return "another run"


@contextmanager
def output_lock(site_out: str | os.PathLike[str], wait: bool = True, timeout_s: float | None = None,
                on_wait: Callable[[str], None] | None = None) -> Iterator[Path]:
    """Hold the lock of `site_out` (created when missing) for the body of the ``with``.

    wait: when another run holds it, wait for it (up to timeout_s, None: as long as it takes; calling
    ``on_wait(holder)`` once) rather than raising OutputBusy naming the holder at once. Once held, the
    temporaries of killed runs are removed from site_out and its cache folders.
    """
    site_out = Path(site_out)
    site_out.mkdir(parents=True, exist_ok=True)
    path = site_out / LOCK_FILE
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        _acquire(fd, path, wait, timeout_s, on_wait)
        _write_holder(fd)
        remove_run_leftovers(site_out)
        try:
            yield path
        finally:
            os.ftruncate(fd, 0)  # nobody holds it now; the file itself stays (others may have it open)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _acquire(fd: int, path: Path, wait: bool, timeout_s: float | None,
             on_wait: Callable[[str], None] | None) -> None:
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    told = False
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            pass
        holder = describe_holder(path)
        if not wait or (deadline is not None and time.monotonic() >= deadline):
            raise OutputBusy(f"{path.parent}: another bimlabel run is writing here ({holder}); "
                             "wait for it to finish or use another --out")
        if not told and on_wait is not None:
            on_wait(holder)
            told = True
        time.sleep(POLL_S)


def _write_holder(fd: int) -> None:
    holder = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "command": " ".join(sys.argv)[:200]}
    data = (json.dumps(holder) + "\n").encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)


LEFTOVER_FOLDERS = ("", "report", "report/visibility", "cache", "cache/batches", "cache/inputs")
"""Folders of OUT/<site> where runs write temporaries; the folders in cache/observations and cache/inputs,
and every folder below cache/images, too. (The models are in the user's model cache, which cleans up
after killed writers itself: bimlabel_core.files.user_cache.evict; a cache/models of older versions is
left alone.)"""


def remove_run_leftovers(site_out: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporaries that killed runs left in `site_out`'s folders; only while holding its
    lock. Returns what was removed."""
    site_out = Path(site_out)
    folders = [site_out / name for name in LEFTOVER_FOLDERS]
    for parent in ("observations", "inputs"):
        try:
            folders += [Path(entry.path) for entry in os.scandir(site_out / "cache" / parent) if entry.is_dir()]
        except FileNotFoundError:
            pass
    for root, dirs, _ in os.walk(site_out / "cache" / "images"):  # photos may sit in sub-folders
        dirs[:] = [d for d in dirs if not TEMPORARY_PATTERN.match(d)]
        folders.append(Path(root))
    removed: list[Path] = []
    for folder in folders:
        removed += remove_stale_temporaries(folder)
    for name in LEGACY_TEMPORARIES:  # fixed names of earlier versions
        path = site_out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
            removed.append(path)
    return removed


LEGACY_TEMPORARIES = (".staging", ".dataset.old", ".crops.old", "cache/.dataset-inputs.json.tmp")
"""Temporaries that versions before unique names left under fixed names."""
