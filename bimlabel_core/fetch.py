"""Photos from local folders, SMB, SFTP and S3 through fsspec: listing, resumable download, retries.

A file is written to ``dest/.<name>.part`` and renamed to ``dest/<name>`` once its size matches the
listing, so a complete-looking file is a complete file and a rerun skips it. Connection errors are
retried per file with a fresh filesystem (``skip_instance_cache=True``): a cached fsspec SMB instance
keeps talking to a dead connection after a server restart. smbclient pools one connection per server
for the whole process, so every batch fetching at once shares it: logins to one server are made one at
a time (concurrent session set-ups on one connection fail as a refused login), at most
``MAX_TRANSFERS_PER_SERVER`` files are read from it at once (more exhaust the connection's SMB
credits), files are opened with shared read access (a retry may reopen a file whose earlier handle the
server has not closed yet), and a retry never closes the pooled connection under the other readers (a
dead one is replaced by smbclient itself). Secrets (storage options named in
``site.SECRET_OPTIONS``) never appear in a log record or an error message.
"""

from __future__ import annotations

import errno
import logging
import os
import posixpath
import stat
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar
from urllib.parse import urlsplit, urlunsplit

from bimlabel_core.site import SECRET_OPTIONS, Site, protocol_of

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
"""Photo file endings :func:`list_images` keeps (compared case-insensitively)."""
DEFAULT_BACKOFF_S = (2.0, 5.0, 15.0)
"""Waits before the 1st, 2nd, 3rd... retry, s; the last one repeats."""
CHUNK_BYTES = 1 << 20
MAX_TRANSFERS_PER_SERVER = 8
"""Files read from one server at once by this process, over all concurrent fetches."""

FetchStatus = Literal["fetched", "skipped", "failed"]
T = TypeVar("T")


@dataclass(frozen=True)
class RemoteFile:
    """A photo in a remote (or local) images folder."""

    name: str
    """Path relative to the images folder, posix separators, no '.' or '..' parts."""
    size: int
    """Bytes, as listed."""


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


def redact_url(url: str) -> str:
    """The URL without a password in its user part (``smb://user:***@host/...``)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.netloc.rsplit("@", 1)[1]
    return urlunsplit(parts._replace(netloc=f"{parts.username}:***@{host}"))


def storage_options_for(url: str, site: Site, environ: Mapping[str, str] | None = None) -> dict[str, Any]:
    """fsspec options for a location of `site`: its ``[storage.<protocol>]`` table, secrets read now.

    ``<option>_env = "VAR"`` becomes ``<option> = environ["VAR"]``; ValueError naming the variable when
    it is unset or empty. Locations whose protocol has no table get ``{}``.
    """
    protocol = protocol_of(url)
    config = site.storage.get(protocol)
    if config is None:
        return {}
    environ = os.environ if environ is None else environ
    options = dict(config.options)
    for option, variable in config.secret_env.items():
        value = environ.get(variable)
        if not value:
            raise ValueError(f"{site.path}: storage.{protocol}.{option}_env: environment variable "
                             f"{variable} is not set (needed for {redact_url(url)})")
        options[option] = value
    return options


def list_images(url: str, storage_options: Mapping[str, Any] | None = None, retries: int = 3,
                backoff_s: Sequence[float] = DEFAULT_BACKOFF_S) -> list[RemoteFile]:
    """The photos under a folder (recursively), sorted by name; hidden files (``.x``) are left out.

    ValueError for a missing folder, a refused login, an unreachable server (after `retries`), or a
    listed name that would leave the folder.
    """
    connector = _Connector(url, storage_options or {}, retries, backoff_s)

    def find(fs: Any) -> dict[str, dict[str, Any]]:
        if fs.info(connector.root)["type"] != "directory":  # find() would return {} for a missing folder
            raise NotADirectoryError(errno.ENOTDIR, "not a folder", connector.root)
        if connector.protocol == "smb":
            return _smb_find(fs, connector.root)
        return fs.find(connector.root, detail=True)

    try:
        listing, _ = connector.call(find)
    except _Failure as failure:
        raise ValueError(connector.message(failure, "listing")) from None
    files = []
    for path, info in listing.items():
        if info.get("type", "file") != "file":
            continue
        name = _relative_name(path, connector.root, url)
        if name.lower().endswith(IMAGE_SUFFIXES) and not any(p.startswith(".") for p in name.split("/")):
            files.append(RemoteFile(name, int(info["size"])))
    return sorted(files, key=lambda f: f.name)


def _smb_find(fs: Any, root: str) -> dict[str, dict[str, Any]]:
    """fs.find(root, detail=True) for an fsspec SMB filesystem, from the directory listings alone.
    fsspec's SMB `ls` asks the server for each entry's details one at a time (4 ms each here: 5 s
    for 1,300 photos); a directory query already returns every entry's size and type."""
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
                found[path] = {"name": path, "type": "file", "size": entry.smb_info.end_of_file}
    return found


def iter_fetch(files: Iterable[RemoteFile], url: str, dest_dir: str | os.PathLike[str],
               storage_options: Mapping[str, Any] | None = None, retries: int = 3,
               backoff_s: Sequence[float] = DEFAULT_BACKOFF_S, workers: int = 4,
               chunk_bytes: int = CHUNK_BYTES) -> Iterator[FetchResult]:
    """Download `files` from folder `url` into `dest_dir`, yielding each result as its file lands.

    Already complete files are yielded first (as 'skipped', without connecting); the rest download on
    `workers` threads and are yielded in completion order, so a caller can render each photo while
    the next ones download. Each file gets ``retries`` more attempts after a connection error or a
    size mismatch, waiting ``backoff_s[i]`` before retry i+1 (the last value repeats). A file the
    server does not have fails alone. ValueError (one line, no secrets) for a refused login or a
    server that cannot be reached after the retries; the files already fetched stay. LocalWriteError
    when `dest_dir` cannot be written. Closing the generator early stops the downloads (partial files
    are removed).
    """
    dest_dir = Path(dest_dir)
    files = sorted(files, key=lambda f: f.name)
    for i, file in enumerate(files):
        _check_name(file.name, url)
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
    connector = _Connector(url, storage_options or {}, retries, backoff_s)
    pool = ThreadPoolExecutor(max_workers=max(1, min(workers, len(pending))), thread_name_prefix="fetch")
    try:
        futures = [pool.submit(_fetch_one, connector, file, dest_dir, chunk_bytes) for file in pending]
        for future in as_completed(futures):
            try:
                result = future.result()
            except _Failure as failure:
                raise ValueError(connector.message(failure, "download")) from None
            yield result
    finally:
        connector.stop.set()
        pool.shutdown(wait=True, cancel_futures=True)


def is_fetched(file: RemoteFile, dest_dir: str | os.PathLike[str]) -> bool:
    """The file is in dest_dir with the listed size (downloads land under a temporary name, then are
    renamed, so such a file is complete)."""
    try:
        found = (Path(dest_dir) / file.name).stat()
    except OSError:
        return False
    return stat.S_ISREG(found.st_mode) and found.st_size == file.size


def fetch_files(files: Iterable[RemoteFile], url: str, dest_dir: str | os.PathLike[str],
                storage_options: Mapping[str, Any] | None = None, retries: int = 3,
                backoff_s: Sequence[float] = DEFAULT_BACKOFF_S,
                on_progress: Callable[[FetchResult, int, int], None] | None = None,
                workers: int = 4) -> FetchReport:
    """:func:`iter_fetch` to the end; ``on_progress(result, done, total)`` after each file."""
    files = list(files)
    results: list[FetchResult] = []
    for result in iter_fetch(files, url, dest_dir, storage_options, retries, backoff_s, workers):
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


def _fetch_one(connector: _Connector, file: RemoteFile, dest_dir: Path, chunk_bytes: int) -> FetchResult:
    target = dest_dir / file.name
    part = target.with_name(f".{target.name}.part")
    remote = posixpath.join(connector.root, file.name)

    def download(fs: Any) -> int:
        written = 0
        try:
            with fs.open(remote, "rb") as source, _local(part.open, "wb") as sink:
                while chunk := source.read(chunk_bytes):
                    if connector.stop.is_set():
                        raise _Stopped()
                    _local(sink.write, chunk)
                    written += len(chunk)
            if written != file.size:
                raise _SizeMismatch(f"received {written} bytes, the listing said {file.size}")
            _local(os.replace, part, target)
        except BaseException:
            part.unlink(missing_ok=True)
            raise
        return written

    _local(part.parent.mkdir, parents=True, exist_ok=True)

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


class LocalWriteError(OSError):
    """The destination folder could not be written (disk full, no permission): raised, never retried."""


def _local(function: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Run a local file operation, turning its OSError into LocalWriteError (so it is not retried)."""
    try:
        return function(*args, **kwargs)
    except OSError as exc:
        raise LocalWriteError(exc.errno, exc.strerror, exc.filename) from None


class _Stopped(Exception):
    """The generator was closed: abandon the file."""


class _SizeMismatch(Exception):
    pass


class _Failure(Exception):
    def __init__(self, kind: str, reason: str, attempts: int):
        super().__init__(reason)
        self.kind, self.reason, self.attempts = kind, reason, attempts


_AUTH_ERRORS = {"LogonFailure", "WrongPassword", "PasswordExpired", "SMBAuthenticationError",
                "AuthenticationException", "BadAuthenticationType", "PasswordRequiredException"}
_CONNECTION_ERRORS = {"SMBException", "SSHException", "EOFError", "TimeoutError", "EndpointConnectionError",
                      "ConnectTimeoutError", "ReadTimeoutError", "ClientConnectorError", "ServerDisconnectedError"}


def _error_kind(exc: BaseException) -> str:
    """'auth', 'missing', 'permanent' (this file only), 'size', 'connection' (retry) or 'bug' (raise;
    local write errors too)."""
    names = {cls.__name__ for cls in type(exc).__mro__}
    if isinstance(exc, LocalWriteError):
        return "bug"
    if names & _AUTH_ERRORS:
        return "auth"
    if isinstance(exc, FileNotFoundError) or "BadNetworkName" in names:
        return "missing"
    if isinstance(exc, _SizeMismatch):
        return "size"
    if isinstance(exc, OSError):
        if exc.errno == errno.ENOENT:
            return "missing"
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EISDIR, errno.ENOTDIR):
            return "permanent"
        return "connection"
    if names & _CONNECTION_ERRORS:
        return "connection"
    if isinstance(exc, ValueError) and str(exc).startswith("Failed to connect to"):
        return "connection"  # smbprotocol's transport wraps socket errors this way
    return "bug"


class _Connector:
    """One fsspec filesystem shared by the download threads, replaced by a fresh one after a failure."""

    def __init__(self, url: str, storage_options: Mapping[str, Any], retries: int,
                 backoff_s: Sequence[float]):
        import fsspec

        if retries < 0 or not backoff_s or min(backoff_s) < 0:
            raise ValueError(f"retries must be >= 0 and backoff_s non-empty and >= 0, got {retries}, "
                             f"{backoff_s}")
        self.url, self.protocol = url, protocol_of(url)
        try:
            self.cls = fsspec.get_filesystem_class(self.protocol)
        except ImportError:
            extra = {"s3": "s3", "sftp": "sftp", "smb": "smb"}.get(self.protocol)
            hint = f"pip install 'bimlabel[{extra}]'" if extra else "install its fsspec backend"
            raise ValueError(f"{redact_url(url)}: reading {self.protocol}:// needs a package that is missing "
                             f"({hint})") from None
        self.kwargs = {**storage_options, **self.cls._get_kwargs_from_urls(url)}  # the URL's host wins
        if self.protocol == "smb":
            self.kwargs.setdefault("register_session_retries", 0)  # our retries wait instead
            self.kwargs.setdefault("share_access", "r")
        self.root = self.cls._strip_protocol(url).rstrip("/") or "/"
        server = (self.protocol, str(self.kwargs.get("host", "")).lower(), self.kwargs.get("port"))
        self._login, self._transfers = _server_gates(server)
        self.retries, self.backoff_s = retries, tuple(backoff_s)
        self.stop = threading.Event()
        self._secrets = [str(v) for k, v in self.kwargs.items() if k in SECRET_OPTIONS and v]
        self._lock = threading.Lock()
        self._fs: Any = None
        self._generation = 0

    def _get(self) -> tuple[Any, int]:
        with self._lock:
            if self._fs is None:
                with self._login:
                    self._fs = self.cls(**self.kwargs, skip_instance_cache=True)
                self._generation += 1
            return self._fs, self._generation

    def _invalidate(self, generation: int) -> None:
        """Forget the filesystem of `generation` (once, however many threads saw it fail). The pooled
        SMB connection is left alone: other fetches may be reading on it, and smbclient replaces it
        on the next login when its transport is closed."""
        with self._lock:
            if self._fs is not None and generation == self._generation:
                self._fs = None

    def call(self, action: Callable[[Any], T], what: str = "") -> tuple[T, int]:
        """``action(fs)`` with retries; (its result, attempts) or _Failure(kind, reason, attempts).

        `what` (a file name) only goes into the log lines.
        """
        kind, reason = "", ""
        for attempt in range(1, self.retries + 2):
            generation = 0
            connecting = True
            try:
                fs, generation = self._get()
                connecting = False
                with self._transfers:
                    return action(fs), attempt
            except _Stopped:
                raise
            except Exception as exc:
                kind = _error_kind(exc)
                if kind == "bug":
                    raise
                reason = self._one_line(exc)
                if kind in ("auth", "missing", "permanent"):
                    raise _Failure(kind, reason, attempt) from None
                if connecting:
                    kind = "unreachable"
                elif kind == "connection":
                    self._invalidate(generation)
            if attempt <= self.retries:
                delay = self.backoff_s[min(attempt - 1, len(self.backoff_s) - 1)]
                log.info("%s: %sattempt %d failed (%s); retrying in %.1f s", redact_url(self.url),
                         f"{what}: " if what else "", attempt, reason, delay)
                if self.stop.wait(delay):
                    raise _Stopped()
        raise _Failure(kind, reason, self.retries + 1)

    def message(self, failure: _Failure, doing: str) -> str:
        """One line for a ValueError: no traceback, no secret."""
        where = redact_url(self.url)
        if failure.kind == "auth":
            user = self.kwargs.get("username")
            return f"{where}: the server refused the login of user {user!r} (wrong user name or password?)"
        if failure.kind == "unreachable":
            return f"{where}: cannot reach the server after {failure.attempts} attempts: {failure.reason}"
        if failure.kind == "missing":
            return f"{where}: folder not found ({failure.reason})"
        return f"{where}: {doing} failed after {failure.attempts} attempts: {failure.reason}"

    def _one_line(self, exc: BaseException) -> str:
        lines = str(exc).strip().splitlines()
        text = f"{type(exc).__name__}: {lines[0]}"[:300] if lines else type(exc).__name__
        for secret in self._secrets:
            text = text.replace(secret, "***")
        return text


_GATES: dict[tuple, tuple[threading.Lock, threading.BoundedSemaphore]] = {}
_GATES_LOCK = threading.Lock()


def _server_gates(server: tuple) -> tuple[threading.Lock, threading.BoundedSemaphore]:
    """(login lock, transfer slots) shared by every fetch from one server in this process. SFTP gets
    one slot: an fsspec SFTP filesystem is one paramiko SFTP channel, which concurrent reads from
    several threads deadlock."""
    with _GATES_LOCK:
        if server not in _GATES:
            slots = 1 if server[0] == "sftp" else MAX_TRANSFERS_PER_SERVER
            _GATES[server] = (threading.Lock(), threading.BoundedSemaphore(slots))
        return _GATES[server]


def _check_name(name: str, url: str) -> None:
    parts = name.split("/")
    if not name or name.startswith("/") or "\\" in name or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"{redact_url(url)}: file name {name!r} is not a relative path inside the folder")


def _relative_name(path: str, root: str, url: str) -> str:
    prefix = root.rstrip("/") + "/"
    if not path.startswith(prefix):
        raise ValueError(f"{redact_url(url)}: listed file {path!r} is outside the folder {root!r}")
    name = path[len(prefix):]
    _check_name(name, url)
    return name


def fetch_location(url: str, dest: str | os.PathLike[str], storage_options: Mapping[str, Any] | None = None,
                   retries: int = 3, backoff_s: Sequence[float] = DEFAULT_BACKOFF_S) -> Path:
    """A remote file or folder (a model, a reconstruction, a table) copied to `dest` (atomically:
    fetched beside it, then renamed); returned as is when `dest` is already complete from a run before.
    """
    import shutil
    import time

    import fsspec

    dest = Path(dest)
    if dest.exists():
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_name(f".{dest.name}.part")
    last: BaseException | None = None
    for attempt in range(retries + 1):
        try:
            fs, path = fsspec.core.url_to_fs(url, skip_instance_cache=True, **dict(storage_options or {}))
            if tmp.exists():
                shutil.rmtree(tmp) if tmp.is_dir() else tmp.unlink()
            if fs.isdir(path):
                fs.get(path.rstrip("/") + "/", str(tmp), recursive=True)
            elif fs.exists(path):
                fs.get(path, str(tmp))
            else:
                raise ValueError(f"{redact_url(url)}: not found")
            os.replace(tmp, dest)
            return dest
        except ValueError:
            raise
        except Exception as exc:  # network and protocol errors of any fsspec backend
            last = exc
            if attempt < retries:
                time.sleep(backoff_s[min(attempt, len(backoff_s) - 1)])
    raise ValueError(f"{redact_url(url)}: cannot fetch after {retries + 1} attempts: "
                     f"{type(last).__name__}: {last}")
