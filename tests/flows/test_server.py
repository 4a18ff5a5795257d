"""`bimlabel server start|stop|status`: a background Prefect server that later runs find and use."""

import os
import signal
import subprocess
import sys
import time

import pytest

from flows import server


def test_a_started_server_is_found_used_and_stopped(tmp_path, monkeypatch):
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    assert server.running_server() is None
    url = server.start(port=14301)
    try:
        assert url == "http://127.0.0.1:14301/api"
        assert server.running_server() == url
        status = subprocess.run([sys.executable, "-m", "flows.cli", "server", "status"], capture_output=True,
                                text=True, timeout=60)
        assert url in status.stdout
        from flows.runtime import configure_prefect

        monkeypatch.delenv("PREFECT_API_URL", raising=False)
        monkeypatch.delenv("PREFECT_API_SSL_CERT_FILE", raising=False)
        configure_prefect()
        import os

        assert os.environ["PREFECT_API_URL"] == url
        # plain HTTP on loopback: Prefect's clients load a one-certificate bundle, not certifi's
        bundle = open(os.environ["PREFECT_API_SSL_CERT_FILE"]).read()
        assert bundle.count("BEGIN CERTIFICATE") == 1
        import ssl

        ssl.create_default_context(cafile=os.environ["PREFECT_API_SSL_CERT_FILE"])  # a valid bundle
        monkeypatch.delenv("PREFECT_API_URL")
        monkeypatch.delenv("PREFECT_API_SSL_CERT_FILE")
    finally:
        assert server.stop()
    assert not server.state_file().exists()


def _children(pid: int) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        try:
            stat = open(f"/proc/{entry}/stat").read()
        except OSError:
            continue
        if entry.isdigit() and int(stat.rsplit(")", 1)[1].split()[1]) == pid:
            found.append(int(entry))
    return found


def _gone(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return True
    return state == "Z"


@pytest.mark.parametrize("ending", ["exits", "is-killed"])
def test_a_runs_temporary_server_ends_with_the_run(tmp_path, ending):
    """Without a server, a run starts its own (Prefect's app, on a free port) and it never outlives
    the run: stopped at exit, and sent SIGTERM by the kernel when the run is killed with SIGKILL."""
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "home")}
    env.pop("PREFECT_API_URL", None)
    code = ("import os, sys, time; from flows.runtime import configure_prefect; configure_prefect(quiet=True); "
            "print(os.environ['PREFECT_API_URL'], flush=True); sys.stdin.readline()")
    run = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env,
                           text=True)
    try:
        url = run.stdout.readline().strip()
        assert url.startswith("http://127.0.0.1:") and server._healthy(url)
        (child,) = _children(run.pid)
        if ending == "exits":
            run.stdin.close()
        else:
            run.send_signal(signal.SIGKILL)
        run.wait(timeout=30)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not (_gone(child) and not server._healthy(url)):
            time.sleep(0.1)
        assert _gone(child) and not server._healthy(url)
    finally:
        run.kill()


def test_a_users_own_api_keeps_its_tls_settings(monkeypatch):
    """Only for a server bimlabel started (plain HTTP on loopback) is Prefect's CA bundle replaced."""
    from flows.runtime import start_prefect

    monkeypatch.setenv("PREFECT_API_URL", "https://prefect.example.invalid/api")
    monkeypatch.delenv("PREFECT_API_SSL_CERT_FILE", raising=False)
    start_prefect(quiet=True)
    assert "PREFECT_API_SSL_CERT_FILE" not in os.environ
    assert os.environ["PREFECT_API_URL"] == "https://prefect.example.invalid/api"


class _Server:
    """A temporary server's health as `_use_the_wait` sees it: down for the first `down` checks."""

    def __init__(self, down: int):
        self.down, self.checks = down, 0

    def answers(self) -> bool:
        self.checks += 1
        return self.checks > self.down


def test_the_wait_for_a_starting_server_loads_what_the_first_tasks_need():
    """While the temporary server starts, the run loads numba's registries and the IFC and COLMAP
    readers, and stops as soon as the server answers."""
    from bimlabel_core import numba_start
    from flows.runtime import FIRST_TASKS_MODULES, _use_the_wait

    up = _Server(down=0)
    _use_the_wait(up)
    assert up.checks == 1  # answered at once: nothing loaded
    starting = _Server(down=len(FIRST_TASKS_MODULES) + 5)
    _use_the_wait(starting)
    assert starting.checks == 1 + len(FIRST_TASKS_MODULES)  # numba's start, then each module
    assert all(name in sys.modules for name in FIRST_TASKS_MODULES)
    assert numba_start._first_kernel.signatures  # numba's registries are loaded
    halfway = _Server(down=2)
    _use_the_wait(halfway)
    assert halfway.checks == 3
