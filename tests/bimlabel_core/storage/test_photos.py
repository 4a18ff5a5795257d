"""Tests of bimlabel_core.storage.photos: listing and fetching photos from local folders, file:// URLs and
a real Samba server (tests/smb_server.py)."""

import logging
import socket
import threading
import time
from pathlib import Path

import pytest

from bimlabel_core.storage.errors import LocalWriteError
from bimlabel_core.storage.options import storage_options_for
from bimlabel_core.storage.photos import FetchResult, RemoteFile, fetch_files, is_fetched, iter_fetch, list_images
from tests.bimlabel_core.storage.storage_cases import (
    FAST,
    assert_same_files,
    password_leaks,
    site_for,
    write_photos,
)


@pytest.fixture(params=["path", "file-url"])
def local_source(request, tmp_path):
    folder = tmp_path / "src"
    photos = write_photos(folder, size=20_000)
    (folder / "notes.txt").write_text("not a photo")
    (folder / ".hidden.jpg").write_bytes(b"x")
    (folder / "scan.PNG").write_bytes(b"png")
    (folder / "plan.tif").write_bytes(b"tif")
    photos.update({"scan.PNG": b"png", "plan.tif": b"tif"})
    url = str(folder) if request.param == "path" else f"file://{folder}/"
    return url, photos


def test_list_images_keeps_photos_only_with_relative_posix_names(local_source):
    url, photos = local_source
    files = list_images(url)
    assert [f.name for f in files] == sorted(photos)
    assert {f.name: f.size for f in files} == {name: len(data) for name, data in photos.items()}


def test_local_files_are_fetched_once_and_a_rerun_skips_them(local_source, tmp_path):
    url, photos = local_source
    files = list_images(url)
    report = fetch_files(files, url, tmp_path / "dest")
    assert report.fetched == tuple(sorted(photos)) and report.skipped == () and report.failed == ()
    assert report.bytes_fetched == sum(len(d) for d in photos.values())
    assert_same_files(tmp_path / "dest", photos)
    again = fetch_files(files, url, tmp_path / "dest")
    assert again.fetched == () and again.skipped == tuple(sorted(photos)) and again.bytes_fetched == 0


def test_a_truncated_local_copy_is_fetched_again(tmp_path):
    photos = write_photos(tmp_path / "src", count=2, size=1000)
    (tmp_path / "dest").mkdir()
    (tmp_path / "dest" / "IMG_0000.jpg").write_bytes(b"half")
    report = fetch_files(list_images(str(tmp_path / "src")), str(tmp_path / "src"), tmp_path / "dest")
    assert report.fetched == tuple(sorted(photos))
    assert_same_files(tmp_path / "dest", photos)


def test_is_fetched_wants_a_file_of_the_listed_size(tmp_path):
    (tmp_path / "a.jpg").write_bytes(b"12345")
    (tmp_path / "b.jpg").mkdir()
    assert is_fetched(RemoteFile("a.jpg", 5), tmp_path)
    assert not is_fetched(RemoteFile("a.jpg", 6), tmp_path)  # truncated or replaced on the server
    assert not is_fetched(RemoteFile("b.jpg", (tmp_path / "b.jpg").stat().st_size), tmp_path)  # a folder
    assert not is_fetched(RemoteFile("c.jpg", 5), tmp_path)
    assert not is_fetched(RemoteFile("a.jpg", 5), tmp_path / "nowhere")


def test_a_missing_local_file_fails_alone(tmp_path):
    photos = write_photos(tmp_path / "src", count=2, size=1000)
    files = [*list_images(str(tmp_path / "src")), RemoteFile("gone.jpg", 10)]
    report = fetch_files(files, str(tmp_path / "src"), tmp_path / "dest", **FAST)
    assert report.fetched == tuple(sorted(photos))
    assert [name for name, _ in report.failed] == ["gone.jpg"]


def test_iter_fetch_yields_complete_files_first_and_each_download_as_it_lands(tmp_path):
    photos = write_photos(tmp_path / "src", count=4, size=1000)
    files = list_images(str(tmp_path / "src"))
    fetch_files(files[:2], str(tmp_path / "src"), tmp_path / "dest")
    results = list(iter_fetch(files, str(tmp_path / "src"), tmp_path / "dest", workers=2))
    assert [r.status for r in results] == ["skipped", "skipped", "fetched", "fetched"]
    assert all(r.path.read_bytes() == photos[r.name] for r in results)


def test_an_unwritable_destination_is_raised_not_retried(tmp_path):
    write_photos(tmp_path / "src", count=1, size=1000)
    (tmp_path / "dest").write_text("a file where the folder should be")
    started = time.monotonic()
    with pytest.raises(LocalWriteError):
        fetch_files(list_images(str(tmp_path / "src")), str(tmp_path / "src"), tmp_path / "dest")
    assert time.monotonic() - started < 1.0  # no backoff waits


def test_closing_iter_fetch_early_stops_and_leaves_no_partial_files(tmp_path):
    write_photos(tmp_path / "src", count=8, size=200_000)
    files = list_images(str(tmp_path / "src"))
    results = iter_fetch(files, str(tmp_path / "src"), tmp_path / "dest", workers=2, chunk_bytes=1024)
    first = next(results)
    results.close()
    assert first.status == "fetched" and first.path.is_file()
    assert [p for p in (tmp_path / "dest").rglob(".*")] == []  # no temporary (hidden) files left


def test_a_missing_folder_and_names_leaving_the_folder_are_refused(tmp_path):
    with pytest.raises(ValueError, match="folder not found"):
        list_images(str(tmp_path / "nope"))
    with pytest.raises(ValueError, match=r"'\.\./x\.jpg' is not a relative path"):
        fetch_files([RemoteFile("../x.jpg", 1)], str(tmp_path), tmp_path / "dest")


# --- a real Samba server -------------------------------------------------------------------------


@pytest.fixture
def smb_photos(smb_server, request):
    """Five ~300 KB photos in a folder of the share named after the test; (url, photos)."""
    import smbclient

    smbclient.reset_connection_cache()  # smbclient reuses a pooled session of the same user otherwise
    folder = request.node.name.replace("[", "_").replace("]", "")
    photos = write_photos(smb_server.root / folder)
    return smb_server.url(folder), photos


def test_photos_are_fetched_over_smb_and_a_rerun_fetches_nothing(smb_server, smb_photos, tmp_path, caplog):
    caplog.set_level(logging.INFO)
    url, photos = smb_photos
    options = smb_server.storage_options()
    files = list_images(url, options)
    assert {f.name: f.size for f in files} == {name: len(data) for name, data in photos.items()}
    report = fetch_files(files, url, tmp_path / "dest", options, **FAST)
    assert report.fetched == tuple(sorted(photos)) and report.failed == ()
    assert report.bytes_fetched == sum(len(d) for d in photos.values())
    assert_same_files(tmp_path / "dest", photos)
    again = fetch_files(files, url, tmp_path / "dest", options, **FAST)
    assert again.fetched == () and again.skipped == tuple(sorted(photos)) and again.bytes_fetched == 0
    assert password_leaks(smb_server.password, caplog, tmp_path / "dest") == []


def test_an_smb_listing_equals_the_local_listing_of_the_same_folder(smb_server, smb_photos, monkeypatch):
    """SMB folders are listed from directory queries alone (not one request per file): the same names
    and sizes as listing the share's folder on disk, nested folders in, hidden ones and non-photos out."""
    url, photos = smb_photos
    folder = smb_server.root / url.rstrip("/").rsplit("/", 1)[1]
    (folder / "a" / "b").mkdir(parents=True)
    (folder / "a" / "b" / "deep.jpeg").write_bytes(b"d" * 1234)
    (folder / ".cache").mkdir()
    (folder / ".cache" / "thumb.jpg").write_bytes(b"t")
    (folder / "notes.txt").write_text("not a photo")
    (folder / "empty").mkdir()
    from fsspec.implementations.smb import SMBFileSystem

    asked = []
    info = SMBFileSystem.info
    monkeypatch.setattr(SMBFileSystem, "info", lambda fs, path, **kw: asked.append(path) or info(fs, path, **kw))
    listed = list_images(url, smb_server.storage_options())
    assert len(asked) == 1  # the folder itself; no request per entry
    local = list_images(str(folder))
    assert [(f.name, f.size) for f in listed] == [(f.name, f.size) for f in local]
    # SMB gives 100 ns ticks, a local listing a float of seconds: the same time to a microsecond or two
    assert all(abs(a.modified_us - b.modified_us) <= 2 for a, b in zip(listed, local, strict=True))
    assert {f.name: f.size for f in listed} == {**{n: len(d) for n, d in photos.items()}, "a/b/deep.jpeg": 1234}


def test_the_site_file_storage_section_reaches_the_smb_server(smb_server, smb_photos, tmp_path, monkeypatch):
    url, photos = smb_photos
    site = site_for(tmp_path, url + "/", username=smb_server.username)
    monkeypatch.setenv("BIMLABEL_TEST_SMB_PASSWORD", smb_server.password)
    options = storage_options_for(site.observations[0].images, site)
    report = fetch_files(list_images(site.observations[0].images, options), site.observations[0].images,
                         tmp_path / "dest", options, **FAST)
    assert report.fetched == tuple(sorted(photos))


def test_a_wrong_password_is_one_clear_line_without_the_password(smb_server, smb_photos, tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    url, photos = smb_photos
    wrong = {"username": smb_server.username, "password": "Wrong-" + smb_server.password}
    files = [RemoteFile(name, len(data)) for name, data in photos.items()]
    for action in (lambda: list_images(url, wrong, **FAST),
                   lambda: fetch_files(files, url, tmp_path, wrong, **FAST)):
        with pytest.raises(ValueError) as caught:
            action()
        message = str(caught.value)
        assert "refused the login of user 'bimlabel-smbtest'" in message
        assert "\n" not in message and "Traceback" not in message and "Wrong-" not in message
        assert caught.value.__cause__ is None and caught.value.__suppress_context__
    assert password_leaks("Wrong-" + smb_server.password, caplog, tmp_path) == []


def test_the_password_is_in_no_debug_log_record_and_no_fetched_file(smb_server, tmp_path, caplog):
    caplog.set_level(logging.DEBUG)  # every logger, smbprotocol's message dumps included
    import smbclient

    smbclient.reset_connection_cache()
    photos = write_photos(smb_server.root / "leak", count=2, size=20_000)
    url, options = smb_server.url("leak"), smb_server.storage_options()
    files = [*list_images(url, options), RemoteFile("IMG_9999.jpg", 1)]
    report = fetch_files(files, url, tmp_path / "dest", options, **FAST)
    assert report.fetched == tuple(sorted(photos)) and len(report.failed) == 1
    smbclient.reset_connection_cache()
    with pytest.raises(ValueError, match="refused the login"):
        list_images(url, {**options, "password": smb_server.password[::-1]}, **FAST)
    assert len(caplog.records) > 100  # the dumps were captured
    assert password_leaks(smb_server.password, caplog, tmp_path / "dest") == []
    assert password_leaks(smb_server.password[::-1], caplog, tmp_path / "dest") == []


@pytest.mark.parametrize("where", ["photos/no-such-folder", "no-such-share"])
def test_a_missing_smb_folder_or_share_is_a_clear_error(smb_server, where):
    url = f"smb://{smb_server.host}:{smb_server.port}/{where}"
    with pytest.raises(ValueError, match=rf"^{url}: folder not found"):
        list_images(url, smb_server.storage_options(), **FAST)


def test_a_file_missing_on_the_server_fails_alone(smb_server, smb_photos, tmp_path):
    url, photos = smb_photos
    files = [*list_images(url, smb_server.storage_options()), RemoteFile("IMG_9999.jpg", 123)]
    report = fetch_files(files, url, tmp_path / "dest", smb_server.storage_options(), **FAST)
    assert report.fetched == tuple(sorted(photos))
    ((name, reason),) = report.failed
    assert name == "IMG_9999.jpg" and "No such file" in reason
    assert not (tmp_path / "dest" / "IMG_9999.jpg").exists()


def test_downloads_survive_a_server_killed_and_restarted_mid_run(smb_server, smb_photos, tmp_path, caplog):
    caplog.set_level(logging.INFO)  # DEBUG would hex-dump every SMB message (slow); see the test below
    url, photos = smb_photos
    options = smb_server.storage_options()
    files = list_images(url, options)
    seen: list[FetchResult] = []
    restart = threading.Timer(0.3, smb_server.start)

    def kill_after_second(result: FetchResult, done: int, total: int) -> None:
        seen.append(result)
        if done == 2:
            smb_server.kill()
            restart.start()

    try:
        report = fetch_files(files, url, tmp_path / "dest", options, retries=4, backoff_s=(0.2, 0.5, 1.0),
                             on_progress=kill_after_second, workers=1)
    finally:
        restart.join()
    assert report.failed == () and report.fetched == tuple(sorted(photos))
    assert max(r.attempts for r in seen) > 1, [(r.name, r.attempts) for r in seen]  # some file was retried
    assert_same_files(tmp_path / "dest", photos)
    assert password_leaks(smb_server.password, caplog, tmp_path / "dest") == []


def test_an_unreachable_server_is_retried_then_a_clear_error(smb_server, tmp_path):
    with socket.socket() as probe:  # a port on 127.0.0.1 that nothing listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    url = f"smb://127.0.0.1:{port}/photos"
    started = time.monotonic()
    expected = rf"^smb://127\.0\.0\.1:{port}/photos: cannot reach the server after 3 attempts: .*refused"
    with pytest.raises(ValueError, match=expected):
        fetch_files([RemoteFile("a.jpg", 1)], url, tmp_path, smb_server.storage_options(), retries=2,
                    backoff_s=(0.1, 0.2))
    assert 0.3 <= time.monotonic() - started < 5


def _replace_keeping_size(path: Path) -> bytes:
    """New bytes of the same length at `path`, with a later modification time."""
    import os

    data = bytes(255 - b for b in path.read_bytes())
    path.write_bytes(data)
    later = path.stat().st_mtime_ns + 5_000_000_000
    os.utime(path, ns=(later, later))
    return data


@pytest.mark.parametrize("where", ["local", "smb"])
def test_a_photo_replaced_by_one_of_the_same_size_is_fetched_again(where, request, tmp_path):
    if where == "smb":
        smb_server = request.getfixturevalue("smb_server")
        source = smb_server.root / f"replaced-{tmp_path.name}"
        url, options = smb_server.url(source.name), smb_server.storage_options()
    else:
        source, options = tmp_path / "src", {}
        url = str(source)
    photos = write_photos(source, count=3, size=5_000)
    dest = tmp_path / "dest"
    files = list_images(url, options, **FAST)
    assert all(f.modified_us is not None for f in files)
    assert fetch_files(files, url, dest, options, **FAST).fetched == tuple(sorted(photos))
    assert fetch_files(list_images(url, options, **FAST), url, dest, options, **FAST).fetched == ()
    name = sorted(photos)[0]
    new = _replace_keeping_size(source / name)
    files = list_images(url, options, **FAST)
    assert not is_fetched(next(f for f in files if f.name == name), dest)
    assert fetch_files(files, url, dest, options, **FAST).fetched == (name,)
    assert (dest / name).read_bytes() == new
    assert all(is_fetched(f, dest) for f in list_images(url, options, **FAST))
