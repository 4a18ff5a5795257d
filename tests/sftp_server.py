"""An SFTP server on 127.0.0.1 for tests: the fixture ``sftp_server``.

paramiko's server side (SSH transport, password authentication, the SFTP subsystem) in a thread of the
test process, serving one folder read-only to one user with a random password; each connection gets
its own transport. The client side under test is fsspec's SFTPFileSystem.
"""

from __future__ import annotations

import os
import secrets
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

HOST = "127.0.0.1"
USERNAME = "bimlabel-sftptest"


@dataclass
class SftpServer:
    root: Path
    port: int
    password: str
    username: str = USERNAME
    host: str = HOST

    def url(self, *parts: str) -> str:
        return "/".join([f"sftp://{self.username}@{self.host}:{self.port}", *parts])

    def storage_options(self) -> dict[str, object]:
        return {"password": self.password, "look_for_keys": False, "allow_agent": False}


def _handlers(root: Path, password: str):
    import paramiko

    class Server(paramiko.ServerInterface):
        def check_auth_password(self, username, offered):
            ok = username == USERNAME and secrets.compare_digest(offered, password)
            return paramiko.AUTH_SUCCESSFUL if ok else paramiko.AUTH_FAILED

        def get_allowed_auths(self, username):
            return "password"

        def check_channel_request(self, kind, chanid):
            return paramiko.OPEN_SUCCEEDED if kind == "session" else paramiko.OPEN_FAILED_ADMINISTRATIVELY_PROHIBITED

    class Handle(paramiko.SFTPHandle):
        pass

    class Folder(paramiko.SFTPServerInterface):
        def _local(self, path: str) -> Path:
            local = (root / path.lstrip("/")).resolve()
            if local != root and root not in local.parents:
                raise PermissionError(path)
            return local

        def _attributes(self, local: Path):
            attributes = paramiko.SFTPAttributes.from_stat(os.stat(local))
            attributes.filename = local.name
            return attributes

        def list_folder(self, path):
            try:
                return [self._attributes(p) for p in sorted(self._local(path).iterdir())]
            except OSError as exc:
                return paramiko.SFTPServer.convert_errno(exc.errno)

        def stat(self, path):
            try:
                return self._attributes(self._local(path))
            except OSError as exc:
                return paramiko.SFTPServer.convert_errno(exc.errno)

        lstat = stat

        def canonicalize(self, path):
            return "/" + str(self._local(path).relative_to(root)).lstrip(".")

        def open(self, path, flags, attr):
            if flags & (os.O_WRONLY | os.O_RDWR):
                return paramiko.SFTP_PERMISSION_DENIED
            try:
                handle = Handle(flags)
                handle.readfile = open(self._local(path), "rb")  # noqa: SIM115 (closed by paramiko)
                return handle
            except OSError as exc:
                return paramiko.SFTPServer.convert_errno(exc.errno)

    return Server, Folder


@pytest.fixture(scope="session")
def sftp_server(tmp_path_factory) -> Iterator[SftpServer]:
    import paramiko
    root = tmp_path_factory.mktemp("sftp-root").resolve()
    password = secrets.token_urlsafe(12)
    host_key = paramiko.RSAKey.generate(2048)
    Server, Folder = _handlers(root, password)
    listener = socket.socket()
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind((HOST, 0))
    listener.listen(16)
    stop = threading.Event()
    transports = []

    def serve() -> None:
        listener.settimeout(0.2)
        while not stop.is_set():
            try:
                client, _ = listener.accept()
            except (TimeoutError, OSError):
                continue
            transport = paramiko.Transport(client)
            transport.add_server_key(host_key)
            transport.set_subsystem_handler("sftp", paramiko.SFTPServer, Folder)
            transport.start_server(server=Server())
            transports.append(transport)

    thread = threading.Thread(target=serve, name="sftp-server", daemon=True)
    thread.start()
    try:
        yield SftpServer(root=root, port=listener.getsockname()[1], password=password)
    finally:
        stop.set()
        thread.join(timeout=5)
        for transport in transports:
            transport.close()
        listener.close()
