"""Listing a folder of a storage: every file below it with its size and modification time, named
relative to the folder (a name that would leave the folder is refused)."""

from __future__ import annotations

import datetime as dt
from collections.abc import Mapping
from typing import Any

from bimlabel_core.files.output_names import check_photo_name
from bimlabel_core.storage.redaction import redact_url


def find_below(fs: Any, protocol: str, root: str) -> dict[str, dict[str, Any]]:
    """``fs.find(root, detail=True)``: every file below the folder `root` by its path, with its listing
    entry; for SMB read from the directory listings alone (:func:`_smb_find`)."""
    if protocol == "smb":
        return _smb_find(fs, root)
    return fs.find(root, detail=True)


def _smb_find(fs: Any, root: str) -> dict[str, dict[str, Any]]:
    """fs.find(root, detail=True) for an fsspec SMB filesystem, from the directory listings alone.
    fsspec's SMB `ls` asks the server for each entry's details in a request of its own; a directory
    query already returns every entry's size, type and last write time."""
    import smbclient
    from fsspec.implementations.smb import _as_unc_path

    found: dict[str, dict[str, Any]] = {}
    folders = [root.rstrip("/")]
    while folders:
        folder = folders.pop()
        for entry in smbclient.scandir(_as_unc_path(fs.host, folder), port=fs._port):
            path = f"{folder}/{entry.name}"
            if entry.is_dir():
                folders.append(path)
            else:
                found[path] = {"name": path, "type": "file", "size": entry.smb_info.end_of_file,
                               "mtime": entry.smb_info.last_write_time}
    return found


def check_name(name: str, url: str) -> None:
    """ValueError unless `name` is a relative posix path inside the folder at `url`."""
    check_photo_name(name, redact_url(url))


def relative_name(path: str, root: str, url: str) -> str:
    """`path` (listed below the folder `root` of `url`) relative to the folder; ValueError when it is
    not below it or its name would leave it."""
    prefix = root.rstrip("/") + "/"
    if not path.startswith(prefix):
        raise ValueError(f"{redact_url(url)}: listed file {path!r} is outside the folder {root!r}")
    name = path[len(prefix):]
    check_name(name, url)
    return name


_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)


def modified_us_of(info: Mapping[str, Any]) -> int | None:
    """A listing entry's modification time ('mtime', else S3's 'LastModified') in whole microseconds
    since the epoch, exact for datetimes; None when it has none. Naive datetimes count as UTC (only
    equality between listings matters)."""
    for key in ("mtime", "LastModified", "last_modified"):
        value = info.get(key)
        if isinstance(value, dt.datetime):
            if value.tzinfo is None:
                value = value.replace(tzinfo=dt.UTC)
            return (value - _EPOCH) // dt.timedelta(microseconds=1)
        if isinstance(value, int | float) and not isinstance(value, bool):
            return round(value * 1_000_000)
    return None
