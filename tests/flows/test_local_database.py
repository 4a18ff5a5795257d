"""flows.local_database: a temporary server skips migrating and registering block types only while the
note left by a full start still holds; a run on such a server is a normal Prefect run."""

import json
import os
import sqlite3
import subprocess
import sys

import pytest

from flows import local_database, server


@pytest.fixture(scope="module")
def migrated_home(tmp_path_factory):
    """A Prefect home whose database a full server start created (and noted)."""
    home = tmp_path_factory.mktemp("migrated")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("PREFECT_HOME", str(home))
        patch.delenv("PREFECT_API_URL", raising=False)
        temporary = server.TemporaryServer()
        try:
            assert temporary.full_start
            temporary.url()
        finally:
            temporary.stop()
            temporary.process.wait(timeout=60)
    return home


@pytest.fixture()
def home(migrated_home, tmp_path, monkeypatch):
    """A private copy of the migrated home, as PREFECT_HOME."""
    copy = tmp_path / "home"
    copy.mkdir()
    with sqlite3.connect(migrated_home / "prefect.db") as source, sqlite3.connect(copy / "prefect.db") as target:
        source.backup(target)
    note = json.loads((migrated_home / local_database.NOTE).read_text())
    (copy / local_database.NOTE).write_text(json.dumps({**note, "database": str(copy / "prefect.db")}))
    for key in [k for k in os.environ if k.startswith(("PREFECT_API_DATABASE", "PREFECT_SERVER_DATABASE"))]:
        monkeypatch.delenv(key)
    monkeypatch.setenv("PREFECT_HOME", str(copy))
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    return copy


def test_a_full_start_leaves_a_note_of_the_revision(migrated_home):
    note = json.loads((migrated_home / local_database.NOTE).read_text())
    with sqlite3.connect(migrated_home / "prefect.db") as db:
        (revision,) = db.execute("SELECT version_num FROM alembic_version").fetchone()
    assert note["revision"] == revision and note["prefect"] == local_database._prefect_version()


def test_the_note_holds_for_the_same_database(home):
    assert local_database.start_settings() == local_database.SKIP_START_WORK


@pytest.mark.parametrize("change", ["revision", "prefect", "no-block-types", "deleted", "url-in-env",
                                    "url-in-profile", "no-note"])
def test_anything_else_gets_prefects_full_start(home, monkeypatch, change):
    note_path = home / local_database.NOTE
    note = json.loads(note_path.read_text())
    if change == "revision":
        with sqlite3.connect(home / "prefect.db") as db:
            db.execute("UPDATE alembic_version SET version_num = 'aaaaaaaaaaaa'")
    elif change == "prefect":
        note_path.write_text(json.dumps({**note, "prefect": "0.0.1"}))
    elif change == "no-block-types":
        with sqlite3.connect(home / "prefect.db") as db:
            db.execute("PRAGMA foreign_keys = OFF")
            db.execute("DELETE FROM block_schema")
            db.execute("DELETE FROM block_type")
    elif change == "deleted":
        (home / "prefect.db").unlink()
    elif change == "url-in-env":
        monkeypatch.setenv("PREFECT_SERVER_DATABASE_CONNECTION_URL", f"sqlite+aiosqlite:///{home}/other.db")
    elif change == "url-in-profile":
        (home / "profiles.toml").write_text('[profiles.local]\nPREFECT_API_DATABASE_CONNECTION_URL = "x"\n')
    else:
        local_database.forget()
    assert local_database.start_settings() == {}


def test_a_run_on_a_server_that_skipped_the_start_work_is_recorded(home):
    """The skipping server serves a real flow run: its state reaches the database."""
    code = (
        "import os\n"
        "from flows import server\n"
        "temporary = server.TemporaryServer()\n"
        "assert not temporary.full_start\n"
        "os.environ['PREFECT_API_URL'] = temporary.api_url\n"
        "temporary.url()\n"
        "from prefect import flow\n"
        "@flow(name='skip-check')\n"
        "def f():\n"
        "    return 7\n"
        "assert f() == 7\n"
        "temporary.stop()\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr
    with sqlite3.connect(home / "prefect.db") as db:
        states = db.execute("SELECT flow_run.state_type FROM flow_run JOIN flow ON flow.id = flow_run.flow_id "
                            "WHERE flow.name = 'skip-check'").fetchall()
    assert states == [("COMPLETED",)]
