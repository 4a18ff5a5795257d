"""Photos and inputs from local folders, SMB, SFTP and S3 through fsspec: listing, resumable download,
retries, revalidation.

A photo is written to a unique temporary name beside ``dest/<name>`` (atomic_files.temporary_name) and
renamed once its size matches the listing, so a complete-looking file is a complete file and a rerun
skips it. An input (a model file, a reconstruction folder, a table; :func:`fetch_location`) is
revalidated on every call against the storage's fingerprint of it, kept beside the copy. Connection errors are
retried per file with a fresh filesystem (``skip_instance_cache=True``): a cached fsspec SMB instance
keeps talking to a dead connection after a server restart. smbclient pools one connection per server
for the whole process, so every batch fetching at once shares it: logins to one server are made one at
a time (concurrent session set-ups on one connection fail as a refused login), at most
``MAX_TRANSFERS_PER_SERVER`` files are read from it at once (more exhaust the connection's SMB
credits), files are opened with shared read access (a retry may reopen a file whose earlier handle the
server has not closed yet), and a retry never closes the pooled connection under the other readers (a
dead one is replaced by smbclient itself). A refused login, a missing file and a refused permission
are never retried. Secrets (storage options whose names ``site.is_secret_option`` matches) never appear
in a log record or an error message.
"""

from __future__ import annotations

import datetime as dt
import difflib
import errno
import hashlib
import inspect
import json
import logging
import os
import posixpath
import shutil
import stat
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar
from urllib.parse import urlsplit, urlunsplit

from bimlabel_core.config.site import ENV_SUFFIX, Site, StorageConfig, is_secret_option, protocol_of
from bimlabel_core.files.atomic_files import replace_folder, temporary_name, write_bytes_atomically
from bimlabel_core.files.output_names import check_photo_name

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
    modified_us: int | None = None
    """Modification time as listed, microseconds since the epoch (None: the listing gives none). A
    fetched copy gets it as its own mtime, so a photo replaced on the server is fetched again."""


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


_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)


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

    ``<option>_env = "VAR"`` becomes ``<option> = environ["VAR"]`` at the same depth (so
    ``client_kwargs = {aws_secret_access_key_env = "AWS_SECRET"}`` works); ValueError naming the
    variable when it is unset or empty, and for an option the protocol does not take
    (:func:`check_storage_options`). Locations whose protocol has no table get ``{}``.
    """
    protocol = protocol_of(url)
    config = site.storage.get(protocol)
    if config is None:
        return {}
    _check_storage_table(site, config)
    environ = os.environ if environ is None else environ
    options = _plain(config.options)
    for dotted, variable in config.secret_env.items():
        value = environ.get(variable)
        if not value:
            raise ValueError(f"{site.path}: storage.{protocol}.{dotted}{ENV_SUFFIX}: environment variable "
                             f"{variable} is not set (needed for {redact_url(url)})")
        *parents, name = dotted.split(".")
        table = options
        for parent in parents:
            table = table.setdefault(parent, {})
        table[name] = value
    return options


def _plain(options: Mapping[str, Any]) -> dict[str, Any]:
    """A nested copy with plain dicts (the site's tables are read-only mappings)."""
    return {k: _plain(v) if isinstance(v, Mapping) else v for k, v in options.items()}


def check_storage_options(site: Site) -> None:
    """ValueError (one line, naming the site file, the key and the option) for an option of a
    ``[storage.<protocol>]`` table that the protocol's fsspec filesystem does not take, or for a
    protocol whose package is missing. Only each table's top-level names are checked (the contents of
    ``client_kwargs`` and the like belong to the library they are passed to)."""
    for config in site.storage.values():
        _check_storage_table(site, config)


def _check_storage_table(site: Site, config: StorageConfig) -> None:
    key = f"storage.{config.protocol}"
    try:
        accepted = accepted_storage_options(config.protocol)
    except ImportError:
        raise ValueError(f"{site.path}: {key}: {_missing_package(config.protocol)}") from None
    written = [(name, name) for name in config.options]
    written += [(dotted + ENV_SUFFIX, dotted) for dotted in config.secret_env if "." not in dotted]
    for name, option in sorted(written):
        if option in accepted:
            continue
        if not accepted:
            raise ValueError(f"{site.path}: {key}.{name}: {config.protocol}:// takes no storage options "
                             f"(remove {option!r})")
        close = difflib.get_close_matches(option, sorted(accepted), n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ValueError(f"{site.path}: {key}.{name}: {option!r} is not an option of {config.protocol}:// "
                         f"({hint}it takes {', '.join(sorted(accepted))})")


_SET_BY_BIMLABEL = frozenset({"skip_instance_cache", "asynchronous", "loop"})
"""Filesystem arguments that a site file may not set: fetching passes them itself, or they make no
sense outside Python (an event loop)."""


def accepted_storage_options(protocol: str) -> frozenset[str]:
    """The option names the fsspec filesystem of `protocol` takes (empty for 'file': a local path
    needs none): its __init__'s named and documented parameters; for 'sftp' also those of
    paramiko.SSHClient.connect, which fsspec passes its other options to. ImportError when the
    protocol's package is missing."""
    if protocol == "file":
        return frozenset()
    import fsspec

    cls = fsspec.get_filesystem_class(protocol)
    names = _parameter_names(cls.__init__) | _documented_names(cls.__doc__) | _documented_names(
        cls.__init__.__doc__)
    if protocol == "sftp":
        import paramiko

        names |= _parameter_names(paramiko.SSHClient.connect) - {"hostname"}  # the URL's host
    return frozenset(names - _SET_BY_BIMLABEL - _var_names(cls.__init__))


def _parameter_names(function: Callable[..., Any]) -> set[str]:
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return {p.name for p in inspect.signature(function).parameters.values() if p.kind in kinds} - {"self"}


def _var_names(function: Callable[..., Any]) -> set[str]:
    kinds = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    return {p.name for p in inspect.signature(function).parameters.values() if p.kind in kinds}


def _documented_names(doc: str | None) -> set[str]:
    """Names in a numpydoc ``Parameters`` section (``name : type`` or ``name: type`` lines), e.g. the
    ``temppath`` and ``host_key_policy`` that fsspec's SFTP filesystem takes from its **ssh_kwargs."""
    lines = inspect.cleandoc(doc or "").splitlines()
    names: set[str] = set()
    inside = False
    for i, line in enumerate(lines):
        heading = i + 1 < len(lines) and set(lines[i + 1].strip()) == {"-"} and line.strip()
        if heading:
            inside = line.strip() == "Parameters"
        elif inside and line[:1].isalpha():
            name = line.split(":", 1)[0].strip()
            if ":" in line and name.isidentifier():
                names.add(name)
    return names


def _missing_package(protocol: str) -> str:
    hints = {"s3": "pip install 'bimlabel[s3]'", "sftp": "pip install 'bimlabel[sftp]'",
             "smb": "pip install smbprotocol"}
    return (f"reading {protocol}:// needs a package that is missing "
            f"({hints.get(protocol, 'install its fsspec backend')})")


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
        raise connector.error(failure, "listing") from None
    files = []
    for path, info in listing.items():
        if info.get("type", "file") != "file":
            continue
        name = _relative_name(path, connector.root, url)
        if name.lower().endswith(IMAGE_SUFFIXES) and not any(p.startswith(".") for p in name.split("/")):
            files.append(RemoteFile(name, int(info["size"]), modified_us_of(info)))
    return sorted(files, key=lambda f: f.name)


def _smb_find(fs: Any, root: str) -> dict[str, dict[str, Any]]:
    """fs.find(root, detail=True) for an fsspec SMB filesystem, from the directory listings alone.
    fsspec's SMB `ls` asks the server for each entry's details one at a time (4 ms each here: 5 s
    for 1,300 photos); a directory query already returns every entry's size, type and last write."""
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
    remote = posixpath.join(connector.root, file.name)

    def download(fs: Any) -> int:
        part = temporary_name(target, "part")  # a fresh name per attempt: nothing shares it
        try:
            _stream(fs, remote, part, file.size, connector.stop, chunk_bytes)
            if file.modified_us is not None:  # the listed time, which is_fetched compares
                _local(os.utime, part, ns=(file.modified_us * 1000, file.modified_us * 1000))
            _local(os.replace, part, target)
        except BaseException:
            part.unlink(missing_ok=True)
            raise
        return file.size

    _local(target.parent.mkdir, parents=True, exist_ok=True)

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


def _stream(fs: Any, remote: str, local: Path, size: int, stop: threading.Event, chunk_bytes: int = CHUNK_BYTES,
            digest: Any = None) -> None:
    """Copy the remote file to `local` in chunks (feeding `digest` when given); _SizeMismatch unless
    exactly `size` bytes arrive, _Stopped when `stop` is set."""
    written = 0
    with fs.open(remote, "rb") as source, _local(local.open, "wb") as sink:
        while chunk := source.read(chunk_bytes):
            if stop.is_set():
                raise _Stopped()
            _local(sink.write, chunk)
            if digest is not None:
                digest.update(chunk)
            written += len(chunk)
    if written != size:
        raise _SizeMismatch(f"received {written} bytes, the listing said {size}")


class StorageError(ValueError):
    """A location could not be read: one line, no traceback, no secret. ``kind`` says why: 'auth' (the
    login was refused), 'missing', 'permanent' (permission denied and the like), 'unreachable' (no
    connection after the retries), 'connection' or 'size' (transfers kept failing)."""

    def __init__(self, message: str, kind: str):
        super().__init__(message)
        self.kind = kind

    @property
    def transient(self) -> bool:
        """Whether trying again later may succeed (never for a refused login or a missing file)."""
        return self.kind in ("unreachable", "connection", "size")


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


_SMB_DENIED = {0xC0000022, 0xC00000CA}
"""NT statuses STATUS_ACCESS_DENIED and STATUS_NETWORK_ACCESS_DENIED, which smbclient raises as an
SMBOSError with errno 0."""
_SMB_SHARING_VIOLATION = 0xC0000043
"""STATUS_SHARING_VIOLATION (errno EPERM in smbclient): another client holds the file; retried."""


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
    status = getattr(exc, "ntstatus", None)
    if status in _SMB_DENIED:
        return "permanent"
    if status == _SMB_SHARING_VIOLATION:
        return "connection"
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
            raise ValueError(f"{redact_url(url)}: {_missing_package(self.protocol)}") from None
        self.kwargs = {**storage_options, **self.cls._get_kwargs_from_urls(url)}  # the URL's host wins
        if self.protocol == "smb":
            self.kwargs.setdefault("register_session_retries", 0)  # our retries wait instead
            self.kwargs.setdefault("share_access", "r")
        self.root = self.cls._strip_protocol(url).rstrip("/") or "/"
        server = (self.protocol, str(self.kwargs.get("host", "")).lower(), self.kwargs.get("port"))
        self._login, self._transfers = _server_gates(server)
        self.retries, self.backoff_s = retries, tuple(backoff_s)
        self.stop = threading.Event()
        self._secrets = _secret_values(self.kwargs)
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

    def error(self, failure: _Failure, doing: str, thing: str = "folder") -> StorageError:
        """One line: no traceback, no secret. `thing`: what a missing location is called."""
        where = redact_url(self.url)
        if failure.kind == "auth":
            user = self.kwargs.get("username")
            message = f"{where}: the server refused the login of user {user!r} (wrong user name or password?)"
        elif failure.kind == "unreachable":
            message = f"{where}: cannot reach the server after {failure.attempts} attempts: {failure.reason}"
        elif failure.kind == "missing":
            message = f"{where}: {thing} not found ({failure.reason})"
        elif failure.kind == "permanent":
            message = f"{where}: {doing} refused: {failure.reason}"
        else:
            message = f"{where}: {doing} failed after {failure.attempts} attempts: {failure.reason}"
        return StorageError(message, failure.kind)

    def _one_line(self, exc: BaseException) -> str:
        lines = str(exc).strip().splitlines()
        text = f"{type(exc).__name__}: {lines[0]}"[:300] if lines else type(exc).__name__
        for secret in self._secrets:
            text = text.replace(secret, "***")
        return text


def _secret_values(options: Mapping[str, Any], inside_secret: bool = False) -> list[str]:
    """The values of the secret options, at any depth (to be masked in messages)."""
    found = []
    for name, value in options.items():
        secret = inside_secret or is_secret_option(str(name))
        if isinstance(value, Mapping):
            found += _secret_values(value, secret)
        elif secret and isinstance(value, str | bytes) and value:
            found.append(value.decode(errors="replace") if isinstance(value, bytes) else value)
    return found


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
    check_photo_name(name, redact_url(url))


def _relative_name(path: str, root: str, url: str) -> str:
    prefix = root.rstrip("/") + "/"
    if not path.startswith(prefix):
        raise ValueError(f"{redact_url(url)}: listed file {path!r} is outside the folder {root!r}")
    name = path[len(prefix):]
    _check_name(name, url)
    return name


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
                   retries: int = 3, backoff_s: Sequence[float] = DEFAULT_BACKOFF_S) -> Path:
    """A remote file or folder (a model, a reconstruction, a table) copied to `dest`, revalidated on
    every call: the copy is kept while the storage's fingerprint of the location equals the one stored
    beside it (:func:`fingerprint_path`), else fetched again under a unique temporary name and put in
    place atomically (a reader sees the old copy or the new one).

    The fingerprint is the location's kind and, for each file (a folder: every file below it, by
    relative name), its size and version (:data:`VERSION_KEYS`); where the storage gives no version, the
    location is downloaded and its SHA-256 compared instead. It is taken before the download, so a file
    changing meanwhile is fetched again on the next call. StorageError (a ValueError: one line, no
    secret) for a refused login, a missing location or a refused permission (not retried) and for
    connection failures after `retries`; LocalWriteError when `dest` cannot be written.
    """
    dest = Path(dest)
    connector = _Connector(url, storage_options or {}, retries, backoff_s)
    stored = _stored_fingerprint(dest)
    _local(dest.parent.mkdir, parents=True, exist_ok=True)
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
                    retries: int = 3, backoff_s: Sequence[float] = DEFAULT_BACKOFF_S) -> bool:
    """Whether the copy at `dest` (made by fetch_location) is of the location as the storage holds it
    now, by fingerprint; False where the storage gives no version (only a download would tell).
    Writes nothing. StorageError as fetch_location's."""
    dest = Path(dest)
    stored = _stored_fingerprint(dest)
    if stored is None:
        return False
    connector = _Connector(url, storage_options or {}, retries, backoff_s)
    try:
        record, _ = connector.call(lambda fs: _remote_fingerprint(fs, connector))
    except _Failure as failure:
        raise connector.error(failure, "listing", thing="file or folder") from None
    hashed = any(not entry["version"] for entry in record["entries"])
    return not hashed and record == stored and _copy_matches(dest, record)


def _refresh(fs: Any, connector: _Connector, dest: Path, stored: dict[str, Any] | None) -> FetchOutcome:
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
        _local(fingerprint.unlink, missing_ok=True)  # no claim about the copy while it is replaced
        _local(_install, tmp, dest, record["kind"])
        text = json.dumps(record, indent=1, sort_keys=True) + "\n"
        _local(write_bytes_atomically, fingerprint, text.encode())
    finally:
        _remove(tmp)
    return "fetched"


def _remote_fingerprint(fs: Any, connector: _Connector) -> dict[str, Any]:
    root = connector.root
    info = fs.info(root)
    if info.get("type") == "directory":
        listing = _smb_find(fs, root) if connector.protocol == "smb" else fs.find(root, detail=True)
        entries = [{"name": _relative_name(path, root, connector.url), "size": int(item["size"]),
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


def _download(fs: Any, connector: _Connector, record: Mapping[str, Any], tmp: Path,
              hashed: bool) -> dict[str, str]:
    """The fingerprinted files into `tmp` (a file, or a folder of them); their SHA-256 when `hashed`."""
    digests = {}
    if record["kind"] == "folder":
        _local(tmp.mkdir)
    for entry in record["entries"]:
        local = tmp / entry["name"] if entry["name"] else tmp
        remote = posixpath.join(connector.root, entry["name"]) if entry["name"] else connector.root
        _local(local.parent.mkdir, parents=True, exist_ok=True)
        digest = hashlib.sha256() if hashed else None
        _stream(fs, remote, local, entry["size"], connector.stop, digest=digest)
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
