"""Tests of bimlabel_core.storage.inputs: remote inputs copied and revalidated by fingerprint, from local
paths, file:// and memory:// URLs and a real Samba server (tests/smb_server.py)."""

import json
import logging
import os
import re
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from bimlabel_core.storage.errors import StorageError
from bimlabel_core.storage.inputs import fetch_location, fingerprint_path
from tests.bimlabel_core.storage.storage_cases import FAST, password_leaks

# --- fetch_location: revalidated on every call ----------------------------------------------------


def _same_copy(path: Path, before: os.stat_result) -> bool:
    """The local copy is the very file (or folder) of `before`: not fetched again."""
    now = path.stat()
    return (now.st_ino, now.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)


def _newer(path: Path, seconds: float = 10.0) -> None:
    """Push a file's modification time forward (a rewrite within one second may keep it)."""
    stat_now = path.stat()
    os.utime(path, ns=(stat_now.st_atime_ns, stat_now.st_mtime_ns + int(seconds * 1e9)))


def _no_temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob(".*") if not p.name.endswith(".fingerprint.json"))


@pytest.mark.parametrize("form", ["path", "file-url"])
def test_a_local_input_is_kept_while_unchanged_and_fetched_again_when_it_changes(tmp_path, form):
    source = tmp_path / "src" / "as_built.csv"
    source.parent.mkdir()
    source.write_text("GlobalId,status\nA,built\n")
    url = str(source) if form == "path" else f"file://{source}"
    dest = tmp_path / "cache" / "as_built.csv"
    assert fetch_location(url, dest) == dest and dest.read_text() == source.read_text()
    fingerprint = json.loads(fingerprint_path(dest).read_text())
    assert fingerprint["kind"] == "file" and fingerprint["entries"][0]["size"] == source.stat().st_size
    first = dest.stat()
    fetch_location(url, dest)
    assert _same_copy(dest, first)  # unchanged: not downloaded again

    source.write_text("GlobalId,status\nA,built\nB,not_built\n")  # longer
    fetch_location(url, dest)
    assert dest.read_text() == source.read_text()
    source.write_text(source.read_text().replace("not_built", "detected!"))  # same size, newer
    _newer(source)
    fetch_location(url, dest)
    assert dest.read_text().endswith("B,detected!\n")
    assert _no_temporaries(dest.parent) == []


def test_a_local_copy_changed_or_removed_by_hand_is_fetched_again(tmp_path):
    (tmp_path / "model.ifc").write_bytes(b"ISO-10303-21;" * 100)
    dest = tmp_path / "cache" / "model.ifc"
    fetch_location(str(tmp_path / "model.ifc"), dest)
    dest.write_bytes(b"truncated")
    fetch_location(str(tmp_path / "model.ifc"), dest)
    assert dest.read_bytes() == b"ISO-10303-21;" * 100
    fingerprint_path(dest).unlink()  # a copy from before fingerprints: fetched once more
    before = dest.stat()
    fetch_location(str(tmp_path / "model.ifc"), dest)
    assert not _same_copy(dest, before) and fingerprint_path(dest).is_file()


def _colmap_folder(folder: Path, seed: int = 0) -> dict[str, bytes]:
    rng = np.random.default_rng(seed)
    files = {name: rng.integers(0, 256, 3000 + i, dtype=np.uint8).tobytes()
             for i, name in enumerate(["cameras.bin", "images.bin", "points3D.bin", "extra/rigs.bin"])}
    for name, data in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)
    return files


def _folder_files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_a_folder_input_is_revalidated_file_by_file(tmp_path):
    source = tmp_path / "sparse" / "0"
    files = _colmap_folder(source)
    dest = tmp_path / "cache" / "2015-06-26-reconstruction"
    fetch_location(f"file://{source}/", dest)
    assert _folder_files(dest) == files
    names = [e["name"] for e in json.loads(fingerprint_path(dest).read_text())["entries"]]
    assert names == sorted(files)
    first = (dest / "cameras.bin").stat()
    fetch_location(f"file://{source}/", dest)
    assert _same_copy(dest / "cameras.bin", first)

    (source / "images.bin").write_bytes(b"\x01" * len(files["images.bin"]))  # same size, newer
    _newer(source / "images.bin")
    fetch_location(f"file://{source}/", dest)
    assert (dest / "images.bin").read_bytes() == b"\x01" * len(files["images.bin"])
    (source / "extra" / "rigs.bin").unlink()
    (source / "frames.bin").write_bytes(b"frames")
    fetch_location(f"file://{source}/", dest)
    assert _folder_files(dest) == _folder_files(source)
    assert _no_temporaries(dest.parent) == []


def test_a_storage_without_modification_times_is_compared_by_content(tmp_path):
    """fsspec's memory filesystem lists no mtime or ETag: the input is downloaded and hashed, and the
    copy is replaced only when the content differs."""
    import fsspec

    memory = fsspec.filesystem("memory")
    url = f"memory://bimlabel-test/{tmp_path.name}/schedule.csv"
    memory.pipe(url, b"GlobalId,planned_start,planned_finish\nA,2015-06-01,2015-06-20\n")
    dest = tmp_path / "schedule.csv"
    fetch_location(url, dest)
    assert "sha256" in json.loads(fingerprint_path(dest).read_text())["entries"][0]
    before = dest.stat()
    fetch_location(url, dest)
    assert _same_copy(dest, before)  # same content: the copy stays
    memory.pipe(url, b"GlobalId,planned_start,planned_finish\nA,2015-06-01,2015-06-29\n")  # same size
    fetch_location(url, dest)
    assert dest.read_bytes().endswith(b"2015-06-29\n")
    assert _no_temporaries(tmp_path) == []


def test_a_location_that_becomes_a_folder_replaces_the_file(tmp_path):
    source = tmp_path / "reconstruction"
    source.write_text("a file first")
    dest = tmp_path / "cache" / "reconstruction"
    fetch_location(str(source), dest)
    source.unlink()
    files = _colmap_folder(source)
    fetch_location(str(source), dest)
    assert _folder_files(dest) == files


def test_concurrent_fetches_of_one_input_use_their_own_temporaries(tmp_path):
    source = tmp_path / "model.ifc"
    source.write_bytes(np.random.default_rng(1).integers(0, 256, 3_000_000, dtype=np.uint8).tobytes())
    dest = tmp_path / "cache" / "model.ifc"
    dest.parent.mkdir()
    (dest.parent / ".model.ifc.part").write_bytes(b"a stale fixed-name part of an older version")
    with ThreadPoolExecutor(max_workers=4) as pool:
        paths = list(pool.map(lambda _: fetch_location(str(source), dest), range(8)))
    assert paths == [dest] * 8 and dest.read_bytes() == source.read_bytes()
    assert _no_temporaries(dest.parent) == [".model.ifc.part"]  # untouched, and nothing of ours left


def test_a_missing_input_is_one_line_and_not_retried(tmp_path):
    started = time.monotonic()
    with pytest.raises(ValueError, match=rf"^file://{tmp_path}/nope\.csv: file or folder not found"):
        fetch_location(f"file://{tmp_path}/nope.csv", tmp_path / "cache" / "nope.csv")  # default backoff
    assert time.monotonic() - started < 1.0


# --- fetch_location on the Samba server ------------------------------------------------------------


@pytest.fixture
def smb_inputs(smb_server, request):
    """A folder of the share named after the test, with an as-built table and a model folder."""
    import smbclient

    smbclient.reset_connection_cache()
    folder = smb_server.root / ("inputs-" + request.node.name.replace("[", "_").replace("]", ""))
    (folder / "sparse").mkdir(parents=True)
    (folder / "as_built.csv").write_text("GlobalId,status\nA,built\n")
    return folder, _colmap_folder(folder / "sparse")


def test_an_smb_file_changed_on_the_server_is_fetched_again_and_an_unchanged_one_is_kept(smb_server, smb_inputs,
                                                                                          tmp_path):
    folder, _ = smb_inputs
    url, options = smb_server.url(folder.name, "as_built.csv"), smb_server.storage_options()
    dest = tmp_path / "cache" / "as_built.csv"
    fetch_location(url, dest, options, **FAST)
    assert dest.read_text() == "GlobalId,status\nA,built\n"
    before = dest.stat()
    fetch_location(url, dest, options, **FAST)
    assert _same_copy(dest, before)

    (folder / "as_built.csv").write_text("GlobalId,status\nA,not_built\n")  # another size
    fetch_location(url, dest, options, **FAST)
    assert dest.read_text() == "GlobalId,status\nA,not_built\n"
    (folder / "as_built.csv").write_text("GlobalId,status\nA,detected\n")  # the same size, newer
    _newer(folder / "as_built.csv")
    fetch_location(url, dest, options, **FAST)
    assert dest.read_text() == "GlobalId,status\nA,detected\n"
    assert _no_temporaries(dest.parent) == []


def test_an_smb_folder_changed_on_the_server_is_fetched_again(smb_server, smb_inputs, tmp_path):
    folder, files = smb_inputs
    url, options = smb_server.url(folder.name, "sparse"), smb_server.storage_options()
    dest = tmp_path / "cache" / "reconstruction"
    fetch_location(url, dest, options, **FAST)
    assert _folder_files(dest) == files
    before = (dest / "points3D.bin").stat()
    fetch_location(url, dest, options, **FAST)
    assert _same_copy(dest / "points3D.bin", before)
    (folder / "sparse" / "points3D.bin").write_bytes(b"\x07" * len(files["points3D.bin"]))
    _newer(folder / "sparse" / "points3D.bin")
    fetch_location(url, dest, options, **FAST)
    assert _folder_files(dest) == {**files, "points3D.bin": b"\x07" * len(files["points3D.bin"])}


def test_a_refused_smb_login_or_permission_fails_at_once_naming_the_user(smb_server, smb_inputs, tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    folder, _ = smb_inputs
    url = smb_server.url(folder.name, "as_built.csv")
    wrong = {"username": smb_server.username, "password": "Wrong-" + smb_server.password}
    started = time.monotonic()
    with pytest.raises(ValueError) as caught:
        fetch_location(url, tmp_path / "as_built.csv", wrong)  # the default retries and backoff
    assert time.monotonic() - started < 2.0
    assert str(caught.value) == (f"{url}: the server refused the login of user 'bimlabel-smbtest' "
                                 f"(wrong user name or password?)")
    assert isinstance(caught.value, StorageError) and not caught.value.transient
    assert password_leaks("Wrong-" + smb_server.password, caplog, tmp_path) == []

    (folder / "secret.csv").write_text("not for the labeller")
    (folder / "secret.csv").chmod(0o000)  # smbd reads as the test user: access denied
    started = time.monotonic()
    with pytest.raises(StorageError, match=rf"^{re.escape(smb_server.url(folder.name, 'secret.csv'))}: "
                                           r"download refused: ") as caught:
        fetch_location(smb_server.url(folder.name, "secret.csv"), tmp_path / "secret.csv",
                       smb_server.storage_options())
    assert time.monotonic() - started < 2.0 and caught.value.kind == "permanent"
    assert not (tmp_path / "secret.csv").exists()
