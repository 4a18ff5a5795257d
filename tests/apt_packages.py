"""Debian packages the test setup installs when they are missing and the tests run as root (Samba for
the NAS tests, Chromium for the report page)."""

from __future__ import annotations

import os
import subprocess


def apt_install(package: str, timeout_s: int = 900) -> str:
    """apt-get install the package (an apt-get update first when it is not known); "" on success, else
    the last line apt-get printed."""
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    install = ["apt-get", "install", "-y", "--no-install-recommends", package]
    result = subprocess.run(install, env=env, capture_output=True, text=True, timeout=timeout_s)
    if result.returncode != 0:
        subprocess.run(["apt-get", "update"], env=env, capture_output=True, timeout=timeout_s)
        result = subprocess.run(install, env=env, capture_output=True, text=True, timeout=timeout_s)
    return (result.stdout + result.stderr).strip().splitlines()[-1] if result.returncode else ""
