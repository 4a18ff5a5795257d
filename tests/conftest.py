"""Shared fixtures: the real third-party data in ../shared/data."""

import os
from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data; skips when absent, fails when CI is set (CI always has it)."""
    if not SHARED_DATA.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"{SHARED_DATA} is missing but CI is set: the real test data must be present")
        pytest.skip(f"{SHARED_DATA} is absent (clone the project beside shared/)")
    return SHARED_DATA
