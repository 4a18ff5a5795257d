"""A real Samba server on 127.0.0.1 for tests: the session fixture ``smb_server``.

smbd runs with a private smb.conf under a temporary folder (its own passdb, lock, state, cache, pid
and log folders; /etc/samba is never read or written), listens only on 127.0.0.1 at a free port
>= 14450, and serves one share, ``photos``, for one user with a random password. Running it needs
root (smbd switches to the user; ``useradd`` adds that user to the system once, and it is removed
again when this fixture added it). Without smbd the fixture installs Debian's ``samba`` package when
it runs as root; when it still cannot run smbd it skips, or fails when the CI variable is set.
"""

from __future__ import annotations

import os
import pwd
import secrets
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

import pytest

from tests.apt_packages import apt_install

HOST = "127.0.0.1"
"""The only address the server listens on."""
SHARE = "photos"
USERNAME = "bimlabel-smbtest"
FIRST_PORT = 14450
READY_TIMEOUT_S = 15.0

SMB_CONF = """\
[global]
  server role = standalone server
  workgroup = WORKGROUP
  security = user
  map to guest = never
  restrict anonymous = 2
  interfaces = {host}
  bind interfaces only = yes
  smb ports = {port}
  disable netbios = yes
  server min protocol = SMB2
  passdb backend = tdbsam:{base}/private/passdb.tdb
  private dir = {base}/private
  lock directory = {base}/lock
  state directory = {base}/state
  cache directory = {base}/cache
  pid directory = {base}/pid
  ncalrpc dir = {base}/ncalrpc
  binddns dir = {base}/binddns
  log file = {base}/log/smbd.log
  log level = 1
  max log size = 0
  config backend = file
  registry shares = no
  usershare max shares = 0
  load printers = no
  printing = bsd
  printcap name = /dev/null
  disable spoolss = yes

[{share}]
  path = {root}
  read only = yes
  valid users = {username}
"""


@dataclass
class SambaServer:
    """A running smbd; ``root`` is the share's folder on this machine (write test files there)."""

    smbd: str
    base: Path
    port: int
    password: str
    host: str = HOST
    share: str = SHARE
    username: str = USERNAME
    start_s: list[float] = field(default_factory=list)
    """Seconds from each start to an accepting port."""
    _process: subprocess.Popen | None = None

    @property
    def root(self) -> Path:
        return self.base / self.share

    @property
    def conf(self) -> Path:
        return self.base / "smb.conf"

    def url(self, *parts: str) -> str:
        """``smb://127.0.0.1:<port>/photos/<parts...>``."""
        return "/".join([f"smb://{self.host}:{self.port}/{self.share}", *parts])

    def storage_options(self) -> dict[str, object]:
        return {"username": self.username, "password": self.password}

    def start(self) -> None:
        """Start smbd and wait until the port accepts connections."""
        if self._process is not None and self._process.poll() is None:
            raise RuntimeError("smbd is already running")
        started = time.monotonic()
        with open(self.base / "log" / "smbd.stdout", "ab") as output:
            # its own session, so kill() reaches smbd and the children it forks per connection
            self._process = subprocess.Popen(
                [self.smbd, "--foreground", "--no-process-group", "-s", str(self.conf)],
                stdin=subprocess.DEVNULL, stdout=output, stderr=subprocess.STDOUT, start_new_session=True)
        while time.monotonic() - started < READY_TIMEOUT_S:
            if self._process.poll() is not None:
                raise RuntimeError(f"smbd exited with {self._process.returncode}: {self.log_tail()}")
            try:
                socket.create_connection((self.host, self.port), timeout=0.5).close()
            except OSError:
                time.sleep(0.02)
                continue
            self.start_s.append(time.monotonic() - started)
            return
        self.kill()
        raise RuntimeError(f"smbd did not open {self.host}:{self.port} in {READY_TIMEOUT_S} s: "
                           f"{self.log_tail()}")

    def kill(self) -> None:
        """SIGKILL smbd and its per-connection children (the process group this fixture started)."""
        process, self._process = self._process, None
        if process is None:
            return
        try:
            os.killpg(process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        process.wait(timeout=10)
        deadline = time.monotonic() + 5.0  # its children, reparented, may take a moment to die
        while _running_in_group(process.pid) and time.monotonic() < deadline:
            time.sleep(0.01)

    def restart(self) -> None:
        self.kill()
        self.start()

    def log_tail(self, lines: int = 20) -> str:
        text = ""
        for name in ("smbd.stdout", "smbd.log"):
            path = self.base / "log" / name
            if path.is_file():
                text += path.read_text(errors="replace")
        return " | ".join(text.strip().splitlines()[-lines:])


def _running_in_group(pgid: int) -> bool:
    """Whether a process of group `pgid` is still running (zombies waiting to be reaped do not count)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def _unavailable(reason: str) -> NoReturn:
    if os.environ.get("CI"):
        pytest.fail(f"a real Samba server is needed when CI is set: {reason}")
    pytest.skip(reason)


def _find(program: str) -> str | None:
    found = shutil.which(program)
    if found:
        return found
    for folder in ("/usr/sbin", "/usr/bin", "/sbin"):
        if os.access(f"{folder}/{program}", os.X_OK):
            return f"{folder}/{program}"
    return None


def _free_port(first: int = FIRST_PORT, count: int = 100) -> int:
    for port in range(first, first + count):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as smbd does: TIME_WAIT is fine
            try:
                probe.bind((HOST, port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free port in {first}..{first + count - 1} on {HOST}")


def _add_user(username: str) -> bool:
    """Add a system user without home or shell when missing; True when this call added it."""
    try:
        pwd.getpwnam(username)
        return False
    except KeyError:
        pass
    useradd = _find("useradd")
    if useradd is None:
        _unavailable("useradd is missing: cannot create the Samba test user")
    subprocess.run([useradd, "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", username],
                   check=True, capture_output=True)
    return True


def _remove_user(username: str) -> None:
    """userdel, retried: it refuses while a process of the user (an smbd child) is still listed."""
    userdel = _find("userdel") or "userdel"
    for _ in range(50):
        if subprocess.run([userdel, username], capture_output=True).returncode == 0:
            return
        time.sleep(0.1)
    warnings.warn(f"could not remove the Samba test user {username!r} (userdel kept failing)", stacklevel=1)


@pytest.fixture(scope="session")
def smb_server() -> Iterator[SambaServer]:
    """A real smbd on 127.0.0.1 serving ``photos`` (see the module docstring)."""
    smbd = _find("smbd")
    if smbd is None and os.geteuid() == 0 and shutil.which("apt-get"):
        failure = apt_install("samba", timeout_s=600)
        smbd = _find("smbd")
        if smbd is None:
            _unavailable(f"smbd is missing and installing samba failed: {failure}")
    if smbd is None:
        _unavailable("smbd is missing (apt-get install samba, or run the tests as root to install it)")
    smbpasswd = _find("smbpasswd")
    if smbpasswd is None:
        _unavailable("smbpasswd is missing (it comes with samba-common-bin)")
    if os.geteuid() != 0:
        _unavailable("smbd has to run as root to serve a share to a password user")

    base = Path(tempfile.mkdtemp(prefix="bimlabel-smb-"))
    base.chmod(0o755)  # smbd reads the share as the test user
    for name in ("private", "lock", "state", "cache", "pid", "ncalrpc", "binddns", "log", SHARE):
        (base / name).mkdir(mode=0o700 if name in ("private", "binddns") else 0o755)
    server = SambaServer(smbd, base, _free_port(), password="Pw-" + secrets.token_urlsafe(12))
    server.conf.write_text(SMB_CONF.format(host=HOST, port=server.port, base=base, share=SHARE,
                                           root=server.root, username=USERNAME))
    added = _add_user(USERNAME)
    try:
        result = subprocess.run([smbpasswd, "-c", str(server.conf), "-a", "-s", USERNAME],
                                input=f"{server.password}\n{server.password}\n", capture_output=True,
                                text=True)
        if result.returncode != 0:
            _unavailable(f"smbpasswd failed: {result.stderr.strip() or result.stdout.strip()}")
        try:
            server.start()
        except RuntimeError as exc:
            _unavailable(str(exc))
        yield server
    finally:
        server.kill()
        if added:
            _remove_user(USERNAME)
        shutil.rmtree(base, ignore_errors=True)
