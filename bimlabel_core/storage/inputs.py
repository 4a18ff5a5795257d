"""Remote inputs (a model file, a reconstruction folder, a table) copied into the cache and revalidated
on every call against the storage's fingerprint of them, kept beside the copy."""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import logging
import os
import posixpath
import shutil
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from bimlabel_core.files.atomic_files import replace_folder, temporary_name, write_bytes_atomically
from bimlabel_core.storage.chunked_copy import copy_in_chunks
from bimlabel_core.storage.connections import DEFAULT_BACKOFF_S, Connector
from bimlabel_core.storage.errors import _Failure, local_io
from bimlabel_core.storage.gates import TransferGates
from bimlabel_core.storage.listing import find_below, relative_name
from bimlabel_core.storage.redaction import redact_url

log = logging.getLogger(__name__)

FINGERPRINT_FORMAT = 1
VERSION_KEYS = ("ETag", "etag", "LastModified", "last_modified", "mtime")
"""What a storage's listing says about a file's version: S3's ETag and LastModified, an mtime
elsewhere. A file with none of them is compared by its content (downloaded and hashed)."""

FetchOutcome = Literal["kept", "fetched"]


def fingerprint_path(dest: str | os.PathLike[str]) -> Path:
    """Where :func:`fetch_location` keeps the fingerprint of the copy at `dest`: its hidden sibling
    ``.<name>.fingerprint.json``."""
    dest = Path(dest)
    return dest.with_name(f".{dest.name}.fingerprint.json")


def fetch_location(url: str, dest: str | os.PathLike[str], storage_options: Mapping[str, Any] | None = None,
                   retries: int = 3, backoff_s: Sequence[float] = DEFAULT_BACKOFF_S, *,
                   gates: TransferGates | None = None) -> Path:
    """A remote file or folder (a model, a reconstruction, a table) copied to `dest`, revalidated on
    every call: the copy is kept while the storage's fingerprint of the location equals the one stored
    beside it (:func:`fingerprint_path`), else fetched again under a unique temporary name and put in
    place atomically (a reader sees the old copy or the new one).

    The fingerprint is the location's kind and, for each file (a folder: every file below it, by
    relative name), its size and version (:data:`VERSION_KEYS`); where the storage gives no version, the
    location is downloaded and its SHA-256 compared instead. It is taken before the download, so a file
    changing meanwhile is fetched again on the next call. StorageError (a ValueError: one line, no
    secret) for a refused login, a missing location or a refused permission (not retried) and for
    connection failures after `retries`; LocalWriteError when `dest` cannot be written. `gates`: shared
    with the other fetches running meanwhile (None: its own).
    """
    dest = Path(dest)
    connector = Connector(url, storage_options or {}, retries, backoff_s, gates)
    stored = _stored_fingerprint(dest)
    local_io(dest.parent.mkdir, parents=True, exist_ok=True)
    try:
        outcome, _ = connector.call(lambda fs: _refresh(fs, connector, dest, stored))
    except _Failure as failure:
        raise connector.error(failure, "download", thing="file or folder") from None
    log.info("%s: %s %s", redact_url(url), "unchanged, keeping" if outcome == "kept" else "new or changed, fetched",
             dest)
    return dest


def input_copy_path(location: str, cache_dir: str | os.PathLike[str], name: str) -> Path:
    """Where the copy of a remote input lives: ``cache_dir/inputs/<digest of the URL>/<name>``, so two
    inputs of one name (``a/model.ifc``, ``b/model.ifc``) never share a copy, and the copy keeps the
    name that the caches keyed by file content also hash."""
    return Path(cache_dir) / "inputs" / hashlib.sha256(location.encode()).hexdigest()[:16] / name


def is_current_copy(url: str, dest: str | os.PathLike[str], storage_options: Mapping[str, Any] | None = None,
                    retries: int = 3, backoff_s: Sequence[float] = DEFAULT_BACKOFF_S, *,
                    gates: TransferGates | None = None) -> bool:
    """Whether the copy at `dest` (made by fetch_location) is of the location as the storage holds it
    now, by fingerprint; False where the storage gives no version (only a download would tell).
    Writes nothing. StorageError as fetch_location's."""
    dest = Path(dest)
    stored = _stored_fingerprint(dest)
    if stored is None:
        return False
    connector = Connector(url, storage_options or {}, retries, backoff_s, gates)
    try:
        record, _ = connector.call(lambda fs: _remote_fingerprint(fs, connector))
    except _Failure as failure:
        raise connector.error(failure, "listing", thing="file or folder") from None
    hashed = any(not entry["version"] for entry in record["entries"])
    return not hashed and record == stored and _copy_matches(dest, record)


def _refresh(fs: Any, connector: Connector, dest: Path, stored: dict[str, Any] | None) -> FetchOutcome:
    """One attempt of fetch_location: fingerprint the location, keep or replace the copy."""
    record = _remote_fingerprint(fs, connector)
    hashed = any(not entry["version"] for entry in record["entries"])
    if not hashed and record == stored and _copy_matches(dest, record):
        return "kept"
    tmp = temporary_name(dest, "part")
    try:
        digests = _download(fs, connector, record, tmp, hashed)
        if hashed:
            record = {**record, "entries": [{**e, "sha256": digests[e["name"]]} for e in record["entries"]]}
            if record == stored and _copy_matches(dest, record):
                return "kept"
        fingerprint = fingerprint_path(dest)
        local_io(fingerprint.unlink, missing_ok=True)  # no claim about the copy while it is replaced
        local_io(_install, tmp, dest, record["kind"])
        text = json.dumps(record, indent=1, sort_keys=True) + "\n"
        local_io(write_bytes_atomically, fingerprint, text.encode())
    finally:
        _remove(tmp)
    return "fetched"


def _remote_fingerprint(fs: Any, connector: Connector) -> dict[str, Any]:
    root = connector.root
    info = fs.info(root)
    if info.get("type") == "directory":
        listing = find_below(fs, connector.protocol, root)
        entries = [{"name": relative_name(path, root, connector.url), "size": int(item["size"]),
                    "version": _version(item)}
                   for path, item in listing.items() if item.get("type", "file") == "file"]
        kind = "folder"
    else:
        entries = [{"name": "", "size": int(info["size"]), "version": _version(info)}]
        kind = "file"
    return {"format": FINGERPRINT_FORMAT, "url": redact_url(connector.url), "kind": kind,
            "entries": sorted(entries, key=lambda e: e["name"])}


def _version(info: Mapping[str, Any]) -> dict[str, Any]:
    """The version fields of one listing entry, as JSON values (datetimes in ISO format)."""
    version = {}
    for key in VERSION_KEYS:
        value = info.get(key)
        if isinstance(value, dt.datetime | dt.date):
            version[key] = value.isoformat()
        elif isinstance(value, bool | int | float | str):
            version[key] = value
        elif value is not None:
            version[key] = str(value)
    return version


def _download(fs: Any, connector: Connector, record: Mapping[str, Any], tmp: Path,
              hashed: bool) -> dict[str, str]:
    """The fingerprinted files into `tmp` (a file, or a folder of them); their SHA-256 when `hashed`."""
    digests = {}
    if record["kind"] == "folder":
        local_io(tmp.mkdir)
    for entry in record["entries"]:
        local = tmp / entry["name"] if entry["name"] else tmp
        remote = posixpath.join(connector.root, entry["name"]) if entry["name"] else connector.root
        local_io(local.parent.mkdir, parents=True, exist_ok=True)
        digest = hashlib.sha256() if hashed else None
        copy_in_chunks(fs, remote, local, entry["size"], connector.stop, digest=digest)
        if digest is not None:
            digests[entry["name"]] = digest.hexdigest()
    return digests


def _copy_matches(dest: Path, record: Mapping[str, Any]) -> bool:
    """The local copy is there, of the recorded kind, with every recorded file at its recorded size."""
    if record["kind"] == "folder" and not (dest.is_dir() and not dest.is_symlink()):
        return False
    for entry in record["entries"]:
        path = dest / entry["name"] if entry["name"] else dest
        try:
            found = path.stat()
        except OSError:
            return False
        if not stat.S_ISREG(found.st_mode) or found.st_size != entry["size"]:
            return False
    return True


def _stored_fingerprint(dest: Path) -> dict[str, Any] | None:
    """The fingerprint recorded with the copy at `dest`; None when there is none (or it is unreadable:
    the location is then fetched again)."""
    try:
        record = json.loads(fingerprint_path(dest).read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("format") == FINGERPRINT_FORMAT else None


def _install(tmp: Path, dest: Path, kind: str) -> None:
    """Put the downloaded `tmp` at `dest` with renames (a file by os.replace, a folder by
    replace_folder); a copy of the other kind there is removed first."""
    if kind == "file":
        if dest.is_dir() and not dest.is_symlink():
            shutil.rmtree(dest)
        os.replace(tmp, dest)
    elif kind == "folder":
        if dest.is_symlink() or dest.is_file():
            dest.unlink()
        replace_folder(tmp, dest)
    else:
        raise ValueError(f"{dest}: unknown kind of location {kind!r}")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)
