"""Whether the local Prefect database needs the work a server does at start: migrating it and
registering block types.

Prefect's server migrates its database and registers every installed block type each time it starts,
even when nothing changed: it runs alembic and imports every Prefect collection installed
(prefect-dask's distributed among them). A server that did that work leaves a note here: which
revision this Prefect version brought the database to (read from Prefect's own tables by
prefect_patches.database_state).
The next temporary server skips both steps only while the note holds: the same Prefect version, the
database at that revision, block types present. Anything else (another database in the environment or
a profile, a new Prefect, a reset or deleted database) and Prefect does its full start.

The home and the database hold every run's parameters and logs, so what bimlabel creates there is the
user's alone: folders 0700, the database file 0600 (SQLite gives its -wal and -shm files the mode of
the database file).
"""

from __future__ import annotations

import json
import os
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from bimlabel_core.files.atomic_files import write_bytes_atomically
from flows.prefect_patches import SKIP_START_WORK, database_state

NOTE = "bimlabel-database.json"


def prefect_home() -> Path:
    return Path(os.environ.get("PREFECT_HOME") or Path.home() / ".prefect").expanduser()


def make_prefect_home() -> Path:
    """prefect_home(), created (with any missing parent) mode 0700 when it is not there."""
    return make_private_folder(prefect_home())


def make_private_folder(folder: Path) -> Path:
    """`folder`, each of it and its parents that is missing created mode 0700; existing ones are left
    as they are."""
    missing = [path for path in (folder, *folder.parents) if not path.exists()]
    for path in reversed(missing):
        try:
            path.mkdir(mode=0o700)
        except FileExistsError:  # another process made it at the same moment
            pass
    if not folder.is_dir():
        raise ValueError(f"{folder}: is not a folder")
    return folder


def prepare_database() -> None:
    """Before a server starts: create Prefect's default database as an empty file of mode 0600 when it
    is missing (SQLite keeps the mode of the file it opens, and gives it to its -wal and -shm files)."""
    database = default_database()
    if database is None or database.exists():
        return
    try:
        os.close(os.open(database, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except FileExistsError:
        pass


def protect_database() -> None:
    """Once a server answers: take group and others' access off the default database's files (one
    made before prepare_database, by an older bimlabel or by Prefect itself, may have the umask's mode)."""
    database = default_database()
    if database is None:
        return
    for path in (database, database.with_name(f"{database.name}-wal"), database.with_name(f"{database.name}-shm")):
        try:
            mode = path.stat().st_mode & 0o777
            if mode & 0o077:
                path.chmod(mode & 0o700)
        except FileNotFoundError:
            pass


def default_database() -> Path | None:
    """Prefect's default SQLite file when this environment uses it; None when a database URL may come
    from the environment or a profile (left to Prefect)."""
    if any(key.startswith(("PREFECT_API_DATABASE", "PREFECT_SERVER_DATABASE")) for key in os.environ):
        return None
    if "PREFECT_PROFILES_PATH" in os.environ:
        return None
    home = prefect_home()
    profiles = home / "profiles.toml"
    if profiles.is_file() and "DATABASE" in profiles.read_text(errors="replace").upper():
        return None
    return home / "prefect.db"


def start_settings() -> dict[str, str]:
    """Environment for a temporary server: SKIP_START_WORK when the note holds, else nothing."""
    database = default_database()
    if database is None or not database.is_file():
        return {}
    try:
        note = json.loads((prefect_home() / NOTE).read_text())
    except (OSError, ValueError):
        return {}
    state = database_state(database)
    current = state is not None and state[1] > 0 and note == {
        "database": str(database), "prefect": _prefect_version(), "revision": state[0]}
    return dict(SKIP_START_WORK) if current else {}


def record_started() -> None:
    """After a server that did its full start answered: note the database's revision."""
    database = default_database()
    state = database_state(database) if database is not None and database.is_file() else None
    if state is None:
        return
    note = {"database": str(database), "prefect": _prefect_version(), "revision": state[0]}
    write_bytes_atomically(prefect_home() / NOTE, json.dumps(note, sort_keys=True).encode())


def forget() -> None:
    """Drop the note (the next temporary server does its full start)."""
    (prefect_home() / NOTE).unlink(missing_ok=True)


def _prefect_version() -> str:
    try:
        return version("prefect")
    except PackageNotFoundError:
        return "unknown"
