"""The connection to one storage location, retried: one fsspec filesystem shared by a call's threads,
replaced by a fresh one after a connection error, each action tried again after a backoff.

A fresh filesystem is made with ``skip_instance_cache=True``: a cached fsspec SMB instance keeps talking
to a dead connection after a server restart. SMB files are opened with shared read access (a retry may
reopen a file whose earlier handle the server has not closed yet), and a retry never closes the pooled
SMB connection under the other readers (smbclient replaces a dead one itself). Logins and transfers
pass through the server's :class:`~bimlabel_core.storage.gates.ServerGates`.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar

from bimlabel_core.config.site import protocol_of
from bimlabel_core.storage.errors import StorageError, _Failure, _Stopped, error_kind
from bimlabel_core.storage.gates import TransferGates
from bimlabel_core.storage.options import missing_package_message
from bimlabel_core.storage.redaction import masked_one_line, redact_url, secret_values

log = logging.getLogger(__name__)

DEFAULT_BACKOFF_S = (2.0, 5.0, 15.0)
"""Waits before the 1st, 2nd, 3rd... retry, s; the last one repeats."""

T = TypeVar("T")


class Connector:
    """One fsspec filesystem shared by the download threads, replaced by a fresh one after a failure.

    `gates`: whose login lock and transfer slots to take turns through (None: gates of its own).
    """

    def __init__(self, url: str, storage_options: Mapping[str, Any], retries: int,
                 backoff_s: Sequence[float], gates: TransferGates | None = None):
        import fsspec

        if retries < 0 or not backoff_s or min(backoff_s) < 0:
            raise ValueError(f"retries must be >= 0 and backoff_s non-empty and >= 0, got {retries}, "
                             f"{backoff_s}")
        self.url, self.protocol = url, protocol_of(url)
        try:
            self.cls = fsspec.get_filesystem_class(self.protocol)
        except ImportError:
            raise ValueError(f"{redact_url(url)}: {missing_package_message(self.protocol)}") from None
        self.kwargs = {**storage_options, **self.cls._get_kwargs_from_urls(url)}  # the URL's host wins
        if self.protocol == "smb":
            self.kwargs.setdefault("register_session_retries", 0)  # our retries wait instead
            self.kwargs.setdefault("share_access", "r")
        self.root = self.cls._strip_protocol(url).rstrip("/") or "/"
        gates = TransferGates() if gates is None else gates
        self._gates = gates.for_server(self.protocol, str(self.kwargs.get("host", "")), self.kwargs.get("port"))
        self.retries, self.backoff_s = retries, tuple(backoff_s)
        self.stop = threading.Event()
        self._secrets = secret_values(self.kwargs)
        self._lock = threading.Lock()
        self._fs: Any = None
        self._generation = 0

    def _get(self) -> tuple[Any, int]:
        with self._lock:
            if self._fs is None:
                with self._gates.login:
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
                with self._gates.transfers:
                    return action(fs), attempt
            except _Stopped:
                raise
            except Exception as exc:
                kind = error_kind(exc)
                if kind == "bug":
                    raise
                reason = masked_one_line(exc, self._secrets)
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
