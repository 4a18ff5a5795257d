"""Local Prefect servers: the background one of `bimlabel server start|stop|status`, which later runs
reuse, and the temporary one a run starts for itself when none is up.

Prefect's own ephemeral API costs a short run several seconds: the run's process imports the whole
server package (about 3 s here) only to start the server in a subprocess, which imports it again, and
then waits for it. A run of `bimlabel label` instead starts the temporary server first thing, before
its own imports and checks, so the two start-ups overlap, and points PREFECT_API_URL at it; it is the
same Prefect app (flows.prefect_app) on the same database, with the UI off as in Prefect's ephemeral
mode, and it is stopped when the run ends. A run uses the background server instead when
PREFECT_API_URL is not set and the server answers its health check.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from flows import local_database

DEFAULT_PORT = 4200
START_TIMEOUT_S = 90.0
"""How long a server may take to answer its health check (a first start migrates a new database)."""


def state_file() -> Path:
    """Where the running server is recorded: beside Prefect's own home when PREFECT_HOME is set (so a
    separate Prefect home never picks up another's server), else in the user's state folder."""
    if os.environ.get("PREFECT_HOME"):
        return Path(os.environ["PREFECT_HOME"]) / "bimlabel-server.json"
    base = Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state"))
    return base / "bimlabel" / "server.json"


def _healthy(url: str, timeout_s: float = 0.5) -> bool:
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=timeout_s) as response:
            return response.status == 200
    except OSError:
        return False


def running_server() -> str | None:
    """The API URL of the background server when it is up, else None."""
    path = state_file()
    if not path.is_file():
        return None
    try:
        state = json.loads(path.read_text())
    except ValueError:
        return None
    if _healthy(state["url"]):
        return state["url"]
    return None


def _launch(port: int, temporary: bool, log, settings: dict[str, str] | None = None) -> subprocess.Popen:
    """uvicorn serving flows.prefect_app on 127.0.0.1:port, with `settings` added to its environment.
    The background server gets a session of its own (it outlives the command that started it); a
    temporary one stays in the run's process group and, on Linux, is sent SIGTERM by the kernel when
    the run dies, even by SIGKILL."""
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "PREFECT__SERVER_FINAL": "1",
           **(settings or {})}
    env.pop("PREFECT_API_URL", None)
    if temporary:  # what Prefect's ephemeral server sets: no UI, only the services a run needs
        env.update({"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1"})
    command = [sys.executable, "-m", "uvicorn", "--factory", "flows.prefect_app:create_app", "--host",
               "127.0.0.1", "--port", str(port), "--log-level", "error", "--lifespan", "on"]
    return subprocess.Popen(command, stdout=log, stderr=log, stdin=subprocess.DEVNULL, env=env,
                            start_new_session=not temporary,
                            preexec_fn=_die_with_parent if temporary and sys.platform == "linux" else None)


def _die_with_parent() -> None:
    """In the child before exec: ask for SIGTERM when the parent exits (prctl PR_SET_PDEATHSIG)."""
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)


def _wait_healthy(process: subprocess.Popen, url: str, log_path: Path, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise ValueError(f"the Prefect server exited at start (see {log_path})")
        if _healthy(url):
            return
        time.sleep(0.05)
    process.terminate()
    raise ValueError(f"the Prefect server did not answer within {timeout_s:.0f} s (see {log_path})")


def start(port: int = DEFAULT_PORT, timeout_s: float = START_TIMEOUT_S) -> str:
    """Start the background server (or find it running); its API URL."""
    url = running_server()
    if url:
        return url
    path = state_file()
    path.parent.mkdir(parents=True, exist_ok=True)
    log_path = path.with_name("server.log")
    with open(log_path, "ab") as log:
        process = _launch(port, temporary=False, log=log)
    url = f"http://127.0.0.1:{port}/api"
    _wait_healthy(process, url, log_path, timeout_s)
    local_database.record_started()
    path.write_text(json.dumps({"pid": process.pid, "url": url}))
    return url


def stop() -> bool:
    path = state_file()
    if not path.is_file():
        return False
    state = json.loads(path.read_text())
    try:
        os.killpg(state["pid"], signal.SIGTERM)
    except ProcessLookupError:
        pass
    path.unlink(missing_ok=True)
    return True


class TemporaryServer:
    """A Prefect server for one run: launched at once, waited for in `url()`, stopped in `stop()`.
    It skips migrating the database and registering block types when an earlier server of this
    Prefect version already did both (flows.local_database)."""

    def __init__(self) -> None:
        home = local_database.prefect_home()
        home.mkdir(parents=True, exist_ok=True)
        self.log_path = home / "bimlabel-run-server.log"
        self.port = _free_port()
        self.api_url = f"http://127.0.0.1:{self.port}/api"
        self.full_start = not (settings := local_database.start_settings())
        with open(self.log_path, "wb") as log:
            self.process = _launch(self.port, temporary=True, log=log, settings=settings)

    def answers(self) -> bool:
        """Whether the server answers its health check now."""
        return _healthy(self.api_url, timeout_s=0.2)

    def url(self, timeout_s: float = START_TIMEOUT_S) -> str:
        """The API URL once the server answers (ValueError when it does not)."""
        _wait_healthy(self.process, self.api_url, self.log_path, timeout_s)
        if self.full_start:
            local_database.record_started()
            self.full_start = False
        return self.api_url

    def stop(self) -> None:
        """SIGTERM, without waiting: the server shuts down gracefully on its own (SQLite keeps every
        committed write), and the run's command returns at once."""
        if self.process.poll() is None:
            self.process.terminate()


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]
