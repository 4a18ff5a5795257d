"""Photos put into the dataset folder: a copy (a copy-on-write clone where the file system has one) or a link."""

from __future__ import annotations

import os
import shutil
import stat
import sys
from pathlib import Path
from typing import Literal

from bimlabel_core.files.atomic_files import temporary_name

PlaceMode = Literal["copy", "symlink", "link"]
"""How place_image puts a file in the dataset: "copy" (a file of its own), "symlink" (an absolute
symbolic link to the source) or "link" (a hard link, for bimlabel's own cache files only)."""


FICLONE = 0x40049409
"""Linux's copy-on-write clone ioctl, _IOW(0x94, 9, int) in linux/fs.h (btrfs, XFS, bcachefs, ...)."""


def place_image(src: str | Path, dst: str | Path, mode: PlaceMode = "copy") -> Path:
    """Put the file src at dst, as `mode` says:

    "copy": a file of its own with src's bytes and modification time (a copy-on-write clone where the
    file system has them, see copy_file); editing it never edits src. For the user's photos.
    "symlink": an absolute symbolic link to src (as given, not resolved).
    "link": a hard link to src, or a copy when dst is on another file system: only for files that
    bimlabel itself made or fetched (its caches), never for a user's photos.

    Atomic (made under a temporary name beside dst, then renamed) and idempotent: nothing happens when
    dst already is what mode makes (is_copy_of src; the same link; src itself, or a copy of it, for "link").
    """
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise ValueError(f"{src}: no such image file")
    if mode not in ("copy", "symlink", "link"):
        raise ValueError(f"{dst}: place mode must be 'copy', 'symlink' or 'link', got {mode!r}")
    dst.parent.mkdir(parents=True, exist_ok=True)
    target = os.path.abspath(src)
    if _already_placed(src, dst, mode, target):
        return dst
    tmp = temporary_name(dst)
    try:
        if mode == "copy":
            copy_file(src, tmp)
        elif mode == "symlink":
            os.symlink(target, tmp)
        else:
            try:
                os.link(src, tmp)
            except OSError:  # another file system (EXDEV) or one without hard links
                copy_file(src, tmp)
        os.replace(tmp, dst)
    finally:
        if os.path.lexists(tmp):
            tmp.unlink()
    return dst


def _already_placed(src: Path, dst: Path, mode: PlaceMode, target: str) -> bool:
    if not os.path.lexists(dst):
        return False
    if mode == "symlink":
        return dst.is_symlink() and os.readlink(dst) == target
    if dst.is_symlink():
        return False
    if mode == "link" and os.path.samefile(src, dst):
        return True
    return is_copy_of(dst, src)


def is_copy_of(path: str | Path, src: str | Path) -> bool:
    """Whether path is a regular file of its own (not a link, not src's inode) with src's size and
    modification time: what place_image(src, path, "copy") makes."""
    try:
        here, there = os.lstat(path), os.stat(src)
    except FileNotFoundError:
        return False
    return (stat.S_ISREG(here.st_mode) and (here.st_dev, here.st_ino) != (there.st_dev, there.st_ino)
            and here.st_size == there.st_size and here.st_mtime_ns == there.st_mtime_ns)


def copy_file(src: str | Path, dst: str | Path) -> Path:
    """Write the new file dst with src's bytes and modification time: a copy-on-write clone (Linux
    FICLONE) where the file system can make one, else a copy (shutil.copyfile: sendfile or
    copy_file_range where the platform has them). dst must not exist; its mode is the default one."""
    src, dst = Path(src), Path(dst)
    with open(src, "rb") as fin, open(dst, "xb") as fout:
        cloned = _clone(fin.fileno(), fout.fileno())
    if not cloned:
        shutil.copyfile(src, dst)
    status = os.stat(src)
    os.utime(dst, ns=(status.st_atime_ns, status.st_mtime_ns))
    return dst


def _clone(src_fd: int, dst_fd: int) -> bool:
    """Make dst_fd a copy-on-write clone of src_fd; False where the system or file system has none."""
    if not sys.platform.startswith("linux"):
        return False
    import fcntl  # POSIX only

    try:
        fcntl.ioctl(dst_fd, FICLONE, src_fd)
    except OSError:  # EOPNOTSUPP / EINVAL (ext4, tmpfs, ...), EXDEV (another file system)
        return False
    return True

