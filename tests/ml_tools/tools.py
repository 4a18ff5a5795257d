"""The ML tools' environment (.venv-mltools, install.sh) seen from the tests: run read_output.py in it, and
find (or, as root, install) the Chromium its Playwright drives."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.apt_packages import apt_install

VENV = Path(__file__).resolve().parents[2] / ".venv-mltools"
READ_OUTPUT = Path(__file__).resolve().with_name("read_output.py")
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome")


def read_with(tool: str, *args: str | Path) -> dict:
    """read_output.py's JSON for `tool`; a skip naming what to run when the environment is missing."""
    if not (VENV / ".installed").is_file():
        pytest.skip(f"the ML tools' environment {VENV} is not installed (make test makes it with "
                    "tests/ml_tools/install.sh)")
    result = subprocess.run([str(VENV / "bin" / "python"), str(READ_OUTPUT), tool, *map(str, args)],
                            capture_output=True, text=True, timeout=600, env={**os.environ, "YOLO_OFFLINE": "1"})
    assert result.returncode == 0, result.stderr[-3000:]
    line = next(x for x in result.stdout.splitlines() if x.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def chromium() -> str:
    """The path of a Chromium; Debian's package is installed when missing and the tests run as root."""
    found = next((shutil.which(name) for name in CHROMIUM_NAMES if shutil.which(name)), None)
    failure = ""
    if found is None and os.geteuid() == 0 and shutil.which("apt-get"):
        failure = apt_install("chromium")
        found = shutil.which("chromium")
    if found is None:
        reason = "no Chromium (apt-get install chromium, or run the tests as root to install it)"
        pytest.skip(f"{reason}: installing it failed: {failure}" if failure else reason)
    return found
