"""Photos on SFTP through fsspec (paramiko), against an SFTP server on 127.0.0.1 (tests/sftp_server.py)."""

import logging

import pytest

from bimlabel_core.fetch import RemoteFile, fetch_files, list_images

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
