"""Photos from a folder of a storage: listing them, and the resumable download of a batch on several
threads.

A photo is written to a unique temporary name beside ``dest/<name>`` (atomic_files.temporary_name) and
renamed once its size matches the listing, so a complete-looking file is a complete file and a rerun
skips it. Each file is retried on its own (connections.Connector); a file the server does not have
fails alone, a refused login or an unreachable server stops the batch.
"""

from __future__ import annotations

import errno
import logging
import os
import posixpath
import stat
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from bimlabel_core.files.atomic_files import temporary_name
from bimlabel_core.storage.chunked_copy import CHUNK_BYTES, copy_in_chunks
from bimlabel_core.storage.connections import DEFAULT_BACKOFF_S, Connector
from bimlabel_core.storage.errors import _Failure, local_io
from bimlabel_core.storage.gates import TransferGates
from bimlabel_core.storage.listing import check_name, find_below, modified_us_of, relative_name
from bimlabel_core.storage.redaction import redact_url

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
"""Photo file endings :func:`list_images` keeps (compared case-insensitively)."""

FetchStatus = Literal["fetched", "skipped", "failed"]


@dataclass(frozen=True)
class RemoteFile:
    """A photo in a remote (or local) images folder."""

    name: str
    """Path relative to the images folder, posix separators, no '.' or '..' parts."""
    size: int
    """Bytes, as listed."""
    modified_us: int | None = None
    """Modification time as listed, microseconds since the epoch (None: the listing gives none). A
    fetched copy gets it as its own mtime, so a photo replaced on the server is fetched again."""


@dataclass(frozen=True)
class FetchResult:
    """What happened to one file."""

    name: str
    """RemoteFile.name."""
    path: Path
    """Local destination ``dest_dir / name``; complete when status is 'fetched' or 'skipped'."""
    status: FetchStatus
    """'fetched' (downloaded now), 'skipped' (already complete) or 'failed'."""
    bytes_fetched: int = 0
    """Bytes downloaded by the successful attempt."""
    attempts: int = 0
    """Attempts made (0 for skipped files)."""
    reason: str = ""
    """Why it failed (one line, no secrets); empty otherwise."""


@dataclass(frozen=True)
class FetchReport:
    """All files of one :func:`fetch_files` call; names sorted."""

    fetched: tuple[str, ...]
    skipped: tuple[str, ...]
    """Already present with the listed size: not fetched again."""
    failed: tuple[tuple[str, str], ...]
    """(name, reason) of each file that could not be fetched."""
    bytes_fetched: int

    @property
    def ok(self) -> bool:
        return not self.failed


def list_images(url: str, storage_options: Mapping[str, Any] | None = None, retries: int = 3,
                backoff_s: Sequence[float] = DEFAULT_BACKOFF_S, *,
                gates: TransferGates | None = None) -> list[RemoteFile]:
    """The photos under a folder (recursively), sorted by name; hidden files (``.x``) are left out.

    ValueError for a missing folder, a refused login, an unreachable server (after `retries`), or a
    listed name that would leave the folder. `gates`: shared with the other fetches running meanwhile
    (None: its own).
    """
    connector = Connector(url, storage_options or {}, retries, backoff_s, gates)

    def find(fs: Any) -> dict[str, dict[str, Any]]:
        if fs.info(connector.root)["type"] != "directory":  # find() would return {} for a missing folder
            raise NotADirectoryError(errno.ENOTDIR, "not a folder", connector.root)
        return find_below(fs, connector.protocol, connector.root)

    try:
        listing, _ = connector.call(find)
    except _Failure as failure:
        raise connector.error(failure, "listing") from None
    files = []
    for path, info in listing.items():
        if info.get("type", "file") != "file":
            continue
        name = relative_name(path, connector.root, url)
        if name.lower().endswith(IMAGE_SUFFIXES) and not any(p.startswith(".") for p in name.split("/")):
            files.append(RemoteFile(name, int(info["size"]), modified_us_of(info)))
    return sorted(files, key=lambda f: f.name)


def iter_fetch(files: Iterable[RemoteFile], url: str, dest_dir: str | os.PathLike[str],
               storage_options: Mapping[str, Any] | None = None, retries: int = 3,
               backoff_s: Sequence[float] = DEFAULT_BACKOFF_S, workers: int = 4,
               chunk_bytes: int = CHUNK_BYTES, *, gates: TransferGates | None = None) -> Iterator[FetchResult]:
    """Download `files` from folder `url` into `dest_dir`, yielding each result as its file lands.

    Already complete files are yielded first (as 'skipped', without connecting); the rest download on
    `workers` threads and are yielded in completion order, so a caller can render each photo while
    the next ones download. Each file gets ``retries`` more attempts after a connection error or a
    size mismatch, waiting ``backoff_s[i]`` before retry i+1 (the last value repeats). A file the
    server does not have fails alone. ValueError (one line, no secrets) for a refused login or a
    server that cannot be reached after the retries; the files already fetched stay. LocalWriteError
    when `dest_dir` cannot be written. Closing the generator early stops the downloads (partial files
    are removed). `gates`: shared with the other fetches running meanwhile (None: its own).
    """
    dest_dir = Path(dest_dir)
    files = sorted(files, key=lambda f: f.name)
    for i, file in enumerate(files):
        check_name(file.name, url)
        if i and files[i - 1].name == file.name:
            raise ValueError(f"{redact_url(url)}: file {file.name!r} is listed twice")
    pending: list[RemoteFile] = []
    for file in files:
        target = dest_dir / file.name
        if is_fetched(file, dest_dir):
            yield FetchResult(file.name, target, "skipped")
        else:
            pending.append(file)
    if not pending:
        return
    connector = Connector(url, storage_options or {}, retries, backoff_s, gates)
    pool = ThreadPoolExecutor(max_workers=max(1, min(workers, len(pending))), thread_name_prefix="fetch")
    try:
        futures = [pool.submit(_fetch_one, connector, file, dest_dir, chunk_bytes) for file in pending]
        for future in as_completed(futures):
            try:
                result = future.result()
            except _Failure as failure:
                raise connector.error(failure, "download") from None
            yield result
    finally:
        connector.stop.set()
        pool.shutdown(wait=True, cancel_futures=True)


def is_fetched(file: RemoteFile, dest_dir: str | os.PathLike[str]) -> bool:
    """The file is in dest_dir with the listed size and, where the listing gives one, its modification
    time (downloads land under a temporary name, then are renamed, so such a file is complete; a
    photo replaced on the server since is fetched again)."""
    try:
        found = (Path(dest_dir) / file.name).stat()
    except OSError:
        return False
    if file.modified_us is not None and found.st_mtime_ns // 1000 != file.modified_us:
        return False  # replaced on the server since it was fetched (fetches stamp the listed time)
    return stat.S_ISREG(found.st_mode) and found.st_size == file.size


def fetch_files(files: Iterable[RemoteFile], url: str, dest_dir: str | os.PathLike[str],
                storage_options: Mapping[str, Any] | None = None, retries: int = 3,
                backoff_s: Sequence[float] = DEFAULT_BACKOFF_S,
                on_progress: Callable[[FetchResult, int, int], None] | None = None,
                workers: int = 4, *, gates: TransferGates | None = None) -> FetchReport:
    """:func:`iter_fetch` to the end; ``on_progress(result, done, total)`` after each file."""
    files = list(files)
    results: list[FetchResult] = []
    for result in iter_fetch(files, url, dest_dir, storage_options, retries, backoff_s, workers, gates=gates):
        results.append(result)
        if on_progress is not None:
            on_progress(result, len(results), len(files))
    results.sort(key=lambda r: r.name)
    return FetchReport(
        fetched=tuple(r.name for r in results if r.status == "fetched"),
        skipped=tuple(r.name for r in results if r.status == "skipped"),
        failed=tuple((r.name, r.reason) for r in results if r.status == "failed"),
        bytes_fetched=sum(r.bytes_fetched for r in results),
    )


def _fetch_one(connector: Connector, file: RemoteFile, dest_dir: Path, chunk_bytes: int) -> FetchResult:
    target = dest_dir / file.name
    remote = posixpath.join(connector.root, file.name)

    def download(fs: Any) -> int:
        part = temporary_name(target, "part")  # a fresh name per attempt: nothing shares it
        try:
            copy_in_chunks(fs, remote, part, file.size, connector.stop, chunk_bytes)
            if file.modified_us is not None:  # the listed time, which is_fetched compares
                local_io(os.utime, part, ns=(file.modified_us * 1000, file.modified_us * 1000))
            local_io(os.replace, part, target)
        except BaseException:
            part.unlink(missing_ok=True)
            raise
        return file.size

    local_io(target.parent.mkdir, parents=True, exist_ok=True)

    try:
        written, attempts = connector.call(download, file.name)
    except _Failure as failure:
        if failure.kind in ("auth", "unreachable"):
            raise
        reason = failure.reason
        if failure.attempts > 1:
            reason += f" (after {failure.attempts} attempts)"
        log.warning("fetch %s: %s failed: %s", redact_url(connector.url), file.name, reason)
        return FetchResult(file.name, target, "failed", attempts=failure.attempts, reason=reason)
    return FetchResult(file.name, target, "fetched", written, attempts)
