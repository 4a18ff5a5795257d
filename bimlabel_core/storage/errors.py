"""What can go wrong reading a storage, and what of it is retried: the errors a caller sees
(StorageError and its kind, LocalWriteError), the signals between the storage modules (the underscored
exceptions, never seen by a caller) and the sorting of a library's exception into a kind.

A refused login, a missing file and a refused permission are never retried, nor is a failed local
write; connection errors, a sharing violation and a size mismatch are.
"""

from __future__ import annotations

import errno
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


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


class LocalWriteError(OSError):
    """The destination folder could not be written (disk full, no permission): raised, never retried."""


def local_io(function: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Run a local file operation, turning its OSError into LocalWriteError (so it is not retried)."""
    try:
        return function(*args, **kwargs)
    except OSError as exc:
        raise LocalWriteError(exc.errno, exc.strerror, exc.filename) from None


class _Stopped(Exception):
    """The generator was closed: abandon the file."""


class _SizeMismatch(Exception):
    """Another number of bytes arrived than the listing said (retried). Its class name starts the
    failure reason."""


class _Failure(Exception):
    """An action that failed for good: its kind (as StorageError's), a one-line reason, attempts made."""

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


def error_kind(exc: BaseException) -> str:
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
