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


MODEL_CACHE = Path(__file__).resolve().parents[1] / ".cache" / "test-models"
"""Triangulated models shared by test runs (ignored by git; a clean clone rebuilds it)."""


@pytest.fixture(scope="session")
def schependomlaan_files(shared_data) -> list[Path]:
    files = sorted((shared_data / "ifc" / "schependomlaan").glob("*.ifczip"))
    assert len(files) == 13
    return files


@pytest.fixture(scope="session")
def schependomlaan_model(schependomlaan_files):
    """The 13 Schependomlaan files as one federated model (through the model cache)."""
    from bimlabel_core.bim.ifc_model import IngestSettings
    from bimlabel_core.bim.model_cache import load_model

    return load_model(schependomlaan_files, IngestSettings(), MODEL_CACHE)


@pytest.fixture(scope="session")
def tekla_model(shared_data):
    """ifc/samples/tekla_mini_project.ifc (through the model cache)."""
    from bimlabel_core.bim.ifc_model import IngestSettings
    from bimlabel_core.bim.model_cache import load_model

    return load_model([shared_data / "ifc" / "samples" / "tekla_mini_project.ifc"], IngestSettings(), MODEL_CACHE)


# the real Samba server (tests/smb_server.py) and an SFTP server (tests/sftp_server.py)
from tests.sftp_server import sftp_server  # noqa: E402, F401
from tests.smb_server import smb_server  # noqa: E402, F401


@pytest.fixture(scope="session", autouse=True)
def private_prefect_home(tmp_path_factory):
    """Flows in tests use their own Prefect database, never the user's ~/.prefect (another Prefect
    version may have migrated that one); subprocesses inherit it through the environment."""
    home = tmp_path_factory.mktemp("prefect-home")
    previous = {k: os.environ.get(k) for k in ("PREFECT_HOME", "PREFECT_API_URL")}
    os.environ["PREFECT_HOME"] = str(home)
    os.environ.pop("PREFECT_API_URL", None)
    yield home
    for key, value in previous.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


@pytest.fixture(scope="session", autouse=True)
def private_user_cache(tmp_path_factory):
    """Runs in tests share a model cache of their own (BIMLABEL_CACHE_DIR), never the user's
    ~/.cache/bimlabel; subprocesses (the `bimlabel` command line) inherit it through the environment."""
    from bimlabel_core.files.user_cache import CACHE_ENV

    folder = tmp_path_factory.mktemp("user-cache")
    previous = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(folder)
    yield folder
    if previous is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = previous
