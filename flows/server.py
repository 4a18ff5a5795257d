"""`bimlabel server start|stop|status`: a local Prefect server in the background that label runs reuse.

Prefect's ephemeral API costs a run several seconds to start and stop; a server started once and found
by later runs (through a small state file) cuts that to a fraction of a second. A run uses it only when
PREFECT_API_URL is not set and the server answers its health check.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

DEFAULT_PORT = 4200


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
    """The API URL of the background server when it is up, else None (a stale state file is removed)."""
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


def start(port: int = DEFAULT_PORT, timeout_s: float = 90.0) -> str:
    url = running_server()
    if url:
        return url
    path = state_file()
    path.parent.mkdir(parents=True, exist_ok=True)
    log = open(path.with_name("server.log"), "ab")
    env = {**os.environ, "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    process = subprocess.Popen([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1",
                                "--port", str(port)], stdout=log, stderr=log, stdin=subprocess.DEVNULL,
                               env=env, start_new_session=True)
    url = f"http://127.0.0.1:{port}/api"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise ValueError(f"the Prefect server exited at start (see {path.with_name('server.log')})")
        if _healthy(url):
            path.write_text(json.dumps({"pid": process.pid, "url": url}))
            return url
        time.sleep(0.25)
    process.terminate()
    raise ValueError(f"the Prefect server did not answer within {timeout_s:.0f} s")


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
