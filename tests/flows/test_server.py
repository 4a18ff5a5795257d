"""`bimlabel server start|stop|status`: a background Prefect server that later runs find and use."""

import subprocess
import sys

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
        configure_prefect()
        import os

        assert os.environ["PREFECT_API_URL"] == url
        monkeypatch.delenv("PREFECT_API_URL")
    finally:
        assert server.stop()
    assert not server.state_file().exists()
