"""Per-server gates that fetches running at the same time pass through: one login to a server at a
time, and a bounded number of files read from it at once.

smbclient pools one connection per server for the whole process, so fetches from one server share it:
concurrent session set-ups on one connection fail as a refused login, and more than
:data:`MAX_TRANSFERS_PER_SERVER` reads at once exhaust the connection's SMB credits. An fsspec SFTP
filesystem is one paramiko SFTP channel, which concurrent reads from several threads deadlock, so an
SFTP server gets one transfer slot. The caller creates a :class:`TransferGates` and hands the same one
to every fetch that is to share them (``tasks.fetch`` holds one for its process); a fetch given none
makes its own.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

MAX_TRANSFERS_PER_SERVER = 8
"""Files read from one server at once through one TransferGates, over all the fetches sharing it."""


@dataclass(frozen=True)
class ServerGates:
    """The gates of one server."""

    login: threading.Lock
    """Held while a filesystem logs in to the server."""
    transfers: threading.BoundedSemaphore
    """One slot per action (a listing, a file's download) running against the server."""


class TransferGates:
    """The :class:`ServerGates` of each server, made on first use; safe to share between threads."""

    def __init__(self) -> None:
        self._servers: dict[tuple[str, str, object], ServerGates] = {}
        self._lock = threading.Lock()

    def for_server(self, protocol: str, host: str, port: object) -> ServerGates:
        """The gates of the server at `host` (compared case-insensitively) and `port` for `protocol`."""
        server = (protocol, host.lower(), port)
        with self._lock:
            if server not in self._servers:
                slots = 1 if protocol == "sftp" else MAX_TRANSFERS_PER_SERVER
                self._servers[server] = ServerGates(threading.Lock(), threading.BoundedSemaphore(slots))
            return self._servers[server]
