"""Photos and inputs on SFTP through fsspec (paramiko), against an SFTP server on 127.0.0.1 (tests/sftp_server.py)."""

import logging
import os
import time

import pytest

from bimlabel_core.storage.errors import StorageError
from bimlabel_core.storage.inputs import fetch_location
from bimlabel_core.storage.photos import RemoteFile, fetch_files, list_images

FAST = {"retries": 2, "backoff_s": (0.1, 0.2)}


@pytest.fixture(scope="module")
def photos(sftp_server):
    photos = {f"IMG_{k:03d}.jpg": bytes([k]) * (40_000 + k) for k in range(4)}
    photos["cam1/IMG_100.JPG"] = b"\xfe" * 60_000
    for name, data in photos.items():
        path = sftp_server.root / "2026-06-15" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    (sftp_server.root / "2026-06-15" / "notes.txt").write_text("not a photo")
    return photos


def test_photos_on_sftp_are_listed_fetched_once_and_a_missing_one_fails_alone(sftp_server, photos, tmp_path,
                                                                               caplog):
    caplog.set_level(logging.DEBUG)
    url, options = sftp_server.url("2026-06-15"), sftp_server.storage_options()
    files = list_images(url, options, **FAST)
    assert {f.name: f.size for f in files} == {name: len(data) for name, data in photos.items()}
    report = fetch_files([*files, RemoteFile("IMG_999.jpg", 5)], url, tmp_path / "dest", options, **FAST)
    assert sorted(report.fetched) == sorted(photos) and [n for n, _ in report.failed] == ["IMG_999.jpg"]
    for name, data in photos.items():
        assert (tmp_path / "dest" / name).read_bytes() == data
    again = fetch_files(files, url, tmp_path / "dest", options, **FAST)
    assert again.fetched == () and again.bytes_fetched == 0
    assert not [r for r in caplog.records if sftp_server.password in r.getMessage()]


def test_a_wrong_sftp_password_is_one_line_without_the_password(sftp_server, photos):
    wrong = {**sftp_server.storage_options(), "password": "Wrong-" + sftp_server.password}
    with pytest.raises(ValueError) as caught:
        list_images(sftp_server.url("2026-06-15"), wrong, **FAST)
    message = str(caught.value)
    assert "refused the login" in message and "\n" not in message and "Wrong-" not in message


def _newer(path, seconds: int = 10) -> None:
    """Push a file's modification time forward by whole seconds (SFTP v3 lists mtimes in seconds)."""
    stat = path.stat()
    os.utime(path, (stat.st_atime, int(stat.st_mtime) + seconds))


@pytest.fixture
def inputs(sftp_server, request):
    folder = sftp_server.root / ("inputs-" + request.node.name)
    (folder / "sparse").mkdir(parents=True)
    (folder / "schedule.csv").write_text("GlobalId,planned_start,planned_finish\nA,2015-06-01,2015-06-20\n")
    files = {"cameras.bin": b"c" * 500, "images.bin": b"i" * 700, "points3D.bin": b"p" * 900}
    for name, data in files.items():
        (folder / "sparse" / name).write_bytes(data)
    return folder, files


def test_an_sftp_file_and_folder_changed_on_the_server_are_fetched_again(sftp_server, inputs, tmp_path):
    folder, files = inputs
    options = sftp_server.storage_options()
    url, dest = sftp_server.url(folder.name, "schedule.csv"), tmp_path / "cache" / "schedule.csv"
    fetch_location(url, dest, options, **FAST)
    before = dest.stat()
    fetch_location(url, dest, options, **FAST)
    assert (dest.stat().st_ino, dest.stat().st_mtime_ns) == (before.st_ino, before.st_mtime_ns)  # kept
    (folder / "schedule.csv").write_text("GlobalId,planned_start,planned_finish\nA,2015-06-01,2015-06-29\n")
    _newer(folder / "schedule.csv")  # the same size, a newer mtime
    fetch_location(url, dest, options, **FAST)
    assert dest.read_text().endswith("2015-06-29\n")
    (folder / "schedule.csv").write_text("GlobalId,planned_start,planned_finish\n")  # shorter
    fetch_location(url, dest, options, **FAST)
    assert dest.read_text() == "GlobalId,planned_start,planned_finish\n"

    url, dest = sftp_server.url(folder.name, "sparse"), tmp_path / "cache" / "reconstruction"
    fetch_location(url, dest, options, **FAST)
    assert {p.name: p.read_bytes() for p in dest.iterdir()} == files
    before = (dest / "images.bin").stat()
    fetch_location(url, dest, options, **FAST)
    assert (dest / "images.bin").stat().st_ino == before.st_ino
    (folder / "sparse" / "images.bin").write_bytes(b"j" * 700)
    _newer(folder / "sparse" / "images.bin")
    fetch_location(url, dest, options, **FAST)
    assert {p.name: p.read_bytes() for p in dest.iterdir()} == {**files, "images.bin": b"j" * 700}
    assert [p.name for p in dest.parent.rglob(".*") if not p.name.endswith(".fingerprint.json")] == []


def test_a_refused_sftp_login_fails_at_once_naming_the_url_and_the_user(sftp_server, inputs, tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    folder, _ = inputs
    wrong = {**sftp_server.storage_options(), "password": "Wrong-" + sftp_server.password}
    url = sftp_server.url(folder.name, "schedule.csv")
    for action in (lambda: fetch_location(url, tmp_path / "schedule.csv", wrong),  # the default retries
                   lambda: list_images(sftp_server.url(folder.name), wrong)):
        started = time.monotonic()
        with pytest.raises(StorageError) as caught:
            action()
        assert time.monotonic() - started < 2.0
        message = str(caught.value)
        assert message.startswith(f"sftp://bimlabel-sftptest@127.0.0.1:{sftp_server.port}/{folder.name}")
        assert message.endswith(": the server refused the login of user 'bimlabel-sftptest' "
                                "(wrong user name or password?)")
        assert caught.value.kind == "auth" and not caught.value.transient
    assert not [r for r in caplog.records if "Wrong-" in r.getMessage()]
    assert not (tmp_path / "schedule.csv").exists()
