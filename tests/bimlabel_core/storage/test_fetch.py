"""Tests of bimlabel_core.storage.fetch: local folders, file:// URLs and a real Samba server (tests/smb_server.py)."""

import json
import logging
import os
import re
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from bimlabel_core.config.site import read_site
from bimlabel_core.storage.fetch import (
    FetchResult,
    LocalWriteError,
    RemoteFile,
    StorageError,
    accepted_storage_options,
    check_storage_options,
    fetch_files,
    fetch_location,
    fingerprint_path,
    is_fetched,
    iter_fetch,
    list_images,
    storage_options_for,
)

FAST = {"retries": 3, "backoff_s": (0.1, 0.2)}
"""Retry settings that keep failing tests quick."""


def _photos(folder: Path, count: int = 5, size: int = 300_000, seed: int = 0) -> dict[str, bytes]:
    """`count` random 'photos' of `size` bytes (one in a subfolder), written under `folder`."""
    rng = np.random.default_rng(seed)
    photos = {}
    for i in range(count):
        name = f"cam{i % 2}/IMG_{i:04d}.JPG" if i == count - 1 else f"IMG_{i:04d}.jpg"
        data = rng.integers(0, 256, size + i, dtype=np.uint8).tobytes()
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(data)
        photos[name] = data
    return photos


def _assert_same_files(dest: Path, photos: dict[str, bytes]) -> None:
    for name, data in photos.items():
        assert (dest / name).read_bytes() == data, name
    assert sorted(p.name for p in dest.rglob(".*")) == []  # no temp files left


@pytest.fixture(params=["path", "file-url"])
def local_source(request, tmp_path):
    folder = tmp_path / "src"
    photos = _photos(folder, size=20_000)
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
    _assert_same_files(tmp_path / "dest", photos)
    again = fetch_files(files, url, tmp_path / "dest")
    assert again.fetched == () and again.skipped == tuple(sorted(photos)) and again.bytes_fetched == 0


def test_a_truncated_local_copy_is_fetched_again(tmp_path):
    photos = _photos(tmp_path / "src", count=2, size=1000)
    (tmp_path / "dest").mkdir()
    (tmp_path / "dest" / "IMG_0000.jpg").write_bytes(b"half")
    report = fetch_files(list_images(str(tmp_path / "src")), str(tmp_path / "src"), tmp_path / "dest")
    assert report.fetched == tuple(sorted(photos))
    _assert_same_files(tmp_path / "dest", photos)


def test_is_fetched_wants_a_file_of_the_listed_size(tmp_path):
    (tmp_path / "a.jpg").write_bytes(b"12345")
    (tmp_path / "b.jpg").mkdir()
    assert is_fetched(RemoteFile("a.jpg", 5), tmp_path)
    assert not is_fetched(RemoteFile("a.jpg", 6), tmp_path)  # truncated or replaced on the server
    assert not is_fetched(RemoteFile("b.jpg", (tmp_path / "b.jpg").stat().st_size), tmp_path)  # a folder
    assert not is_fetched(RemoteFile("c.jpg", 5), tmp_path)
    assert not is_fetched(RemoteFile("a.jpg", 5), tmp_path / "nowhere")


def test_a_missing_local_file_fails_alone(tmp_path):
    photos = _photos(tmp_path / "src", count=2, size=1000)
    files = [*list_images(str(tmp_path / "src")), RemoteFile("gone.jpg", 10)]
    report = fetch_files(files, str(tmp_path / "src"), tmp_path / "dest", **FAST)
    assert report.fetched == tuple(sorted(photos))
    assert [name for name, _ in report.failed] == ["gone.jpg"]


def test_iter_fetch_yields_complete_files_first_and_each_download_as_it_lands(tmp_path):
    photos = _photos(tmp_path / "src", count=4, size=1000)
    files = list_images(str(tmp_path / "src"))
    fetch_files(files[:2], str(tmp_path / "src"), tmp_path / "dest")
    results = list(iter_fetch(files, str(tmp_path / "src"), tmp_path / "dest", workers=2))
    assert [r.status for r in results] == ["skipped", "skipped", "fetched", "fetched"]
    assert all(r.path.read_bytes() == photos[r.name] for r in results)


def test_an_unwritable_destination_is_raised_not_retried(tmp_path):
    _photos(tmp_path / "src", count=1, size=1000)
    (tmp_path / "dest").write_text("a file where the folder should be")
    started = time.monotonic()
    with pytest.raises(LocalWriteError):
        fetch_files(list_images(str(tmp_path / "src")), str(tmp_path / "src"), tmp_path / "dest")
    assert time.monotonic() - started < 1.0  # no backoff waits


def test_closing_iter_fetch_early_stops_and_leaves_no_partial_files(tmp_path):
    _photos(tmp_path / "src", count=8, size=200_000)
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


SITE_WITH_STORAGE = """\
name = "mini"
ifc = "model.ifc"

[storage.smb]
username = "{username}"
password_env = "BIMLABEL_TEST_SMB_PASSWORD"

[[observations]]
date = 2015-06-26
images = "{url}"
reconstruction = "sfm"
registration = "identity"
"""


def _site_for(tmp_path: Path, url: str, username: str = "labeler"):
    path = tmp_path / "site.toml"
    path.write_text(SITE_WITH_STORAGE.format(url=url, username=username))
    return read_site(path)


def test_storage_options_read_the_password_from_the_environment_only(tmp_path, monkeypatch):
    site = _site_for(tmp_path, "smb://nas.example/photos/")
    monkeypatch.delenv("BIMLABEL_TEST_SMB_PASSWORD", raising=False)
    with pytest.raises(ValueError, match=r"site\.toml: storage\.smb\.password_env: environment variable "
                                         r"BIMLABEL_TEST_SMB_PASSWORD is not set"):
        storage_options_for(site.observations[0].images, site)
    assert storage_options_for(str(tmp_path / "photos"), site) == {}  # a local folder needs no secret
    monkeypatch.setenv("BIMLABEL_TEST_SMB_PASSWORD", "s3cret")
    options = storage_options_for(site.observations[0].images, site)
    assert options == {"username": "labeler", "password": "s3cret"}


# --- a real Samba server -------------------------------------------------------------------------


@pytest.fixture
def smb_photos(smb_server, request):
    """Five ~300 KB photos in a folder of the share named after the test; (url, photos)."""
    import smbclient

    smbclient.reset_connection_cache()  # smbclient reuses a pooled session of the same user otherwise
    folder = request.node.name.replace("[", "_").replace("]", "")
    photos = _photos(smb_server.root / folder)
    return smb_server.url(folder), photos


def _password_leaks(password: str, caplog, dest: Path) -> list[str]:
    leaks = [r.name for r in caplog.records if password in r.getMessage() or password in str(r.exc_text)]
    leaks += [str(p) for p in dest.rglob("*") if p.is_file() and password.encode() in p.read_bytes()]
    return leaks


def test_photos_are_fetched_over_smb_and_a_rerun_fetches_nothing(smb_server, smb_photos, tmp_path, caplog):
    caplog.set_level(logging.INFO)
    url, photos = smb_photos
    options = smb_server.storage_options()
    files = list_images(url, options)
    assert {f.name: f.size for f in files} == {name: len(data) for name, data in photos.items()}
    report = fetch_files(files, url, tmp_path / "dest", options, **FAST)
    assert report.fetched == tuple(sorted(photos)) and report.failed == ()
    assert report.bytes_fetched == sum(len(d) for d in photos.values())
    _assert_same_files(tmp_path / "dest", photos)
    again = fetch_files(files, url, tmp_path / "dest", options, **FAST)
    assert again.fetched == () and again.skipped == tuple(sorted(photos)) and again.bytes_fetched == 0
    assert _password_leaks(smb_server.password, caplog, tmp_path / "dest") == []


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
    site = _site_for(tmp_path, url + "/", username=smb_server.username)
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
    assert _password_leaks("Wrong-" + smb_server.password, caplog, tmp_path) == []


def test_the_password_is_in_no_debug_log_record_and_no_fetched_file(smb_server, tmp_path, caplog):
    caplog.set_level(logging.DEBUG)  # every logger, smbprotocol's message dumps included
    import smbclient

    smbclient.reset_connection_cache()
    photos = _photos(smb_server.root / "leak", count=2, size=20_000)
    url, options = smb_server.url("leak"), smb_server.storage_options()
    files = [*list_images(url, options), RemoteFile("IMG_9999.jpg", 1)]
    report = fetch_files(files, url, tmp_path / "dest", options, **FAST)
    assert report.fetched == tuple(sorted(photos)) and len(report.failed) == 1
    smbclient.reset_connection_cache()
    with pytest.raises(ValueError, match="refused the login"):
        list_images(url, {**options, "password": smb_server.password[::-1]}, **FAST)
    assert len(caplog.records) > 100  # the dumps were captured
    assert _password_leaks(smb_server.password, caplog, tmp_path / "dest") == []
    assert _password_leaks(smb_server.password[::-1], caplog, tmp_path / "dest") == []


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
    _assert_same_files(tmp_path / "dest", photos)
    assert _password_leaks(smb_server.password, caplog, tmp_path / "dest") == []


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


@pytest.mark.parametrize("kill", [False, True], ids=["steady", "server-restarted"])
def test_concurrent_batches_share_one_smb_connection_without_failures(smb_server, tmp_path, kill):
    """Several batches fetching at once (the flow's overlapped fetch tasks, 4 download threads each):
    every file arrives, also when smbd is killed and restarted mid-run; no batch's retry tears down
    the connection the others are reading on, and no concurrent login is refused."""
    import smbclient

    smbclient.reset_connection_cache()
    photos = _photos(smb_server.root / "many", count=48, size=1_500_000)
    url, options = smb_server.url("many"), smb_server.storage_options()
    files = list_images(url, options)
    batches = [files[i::6] for i in range(6)]
    done = []
    restart = threading.Timer(0.3, smb_server.start)

    def kill_after_tenth(result: FetchResult, count: int, total: int) -> None:
        done.append(result)
        if kill and len(done) == 10:
            smb_server.kill()
            restart.start()

    def fetch(batch):
        return fetch_files(batch, url, tmp_path / "dest", options, retries=4, backoff_s=(0.2, 0.5, 1.0),
                           on_progress=kill_after_tenth)

    try:
        with ThreadPoolExecutor(max_workers=len(batches)) as pool:
            reports = list(pool.map(fetch, batches))
    finally:
        if kill:
            restart.join()
    assert [r.failed for r in reports] == [()] * len(batches)
    assert sorted(n for r in reports for n in r.fetched) == sorted(photos)
    if kill:
        assert max(r.attempts for r in done) > 1  # the kill did interrupt transfers
    _assert_same_files(tmp_path / "dest", photos)


# --- storage options: nested secrets, unknown options, missing packages -----------------------------


def _storage_site(tmp_path: Path, storage: str):
    path = tmp_path / "site.toml"
    path.write_text('name = "mini"\nifc = "model.ifc"\n\n' + storage + '\n[[observations]]\ndate = 2015-06-26\n'
                    'images = "photos"\nreconstruction = "sfm"\nregistration = "identity"\n')
    return read_site(path)


def test_env_names_inside_nested_tables_are_read_at_the_same_depth(tmp_path):
    site = _storage_site(tmp_path, '[storage.s3]\nendpoint_url = "http://minio:9000"\nkey_env = "K"\n'
                                   'client_kwargs = {region_name = "eu", aws_secret_access_key_env = "S"}\n')
    options = storage_options_for("s3://bucket/model.ifc", site, environ={"K": "id", "S": "s3cret"})
    assert options == {"endpoint_url": "http://minio:9000", "key": "id",
                       "client_kwargs": {"region_name": "eu", "aws_secret_access_key": "s3cret"}}
    options["client_kwargs"]["region_name"] = "changed"  # a plain copy: the site stays as read
    assert site.storage["s3"].options["client_kwargs"]["region_name"] == "eu"
    with pytest.raises(ValueError, match=r"site\.toml: storage\.s3\.client_kwargs\.aws_secret_access_key_env: "
                                         r"environment variable S is not set \(needed for s3://bucket/model\.ifc\)"):
        storage_options_for("s3://bucket/model.ifc", site, environ={"K": "id"})


GOOD_STORAGE = """\
[storage.smb]
username = "labeler"
password_env = "P"
timeout = 30
encrypt = true

[storage.sftp]
port = 2222
look_for_keys = false
allow_agent = false
key_filename_env = "KEY_PATH"
host_key_policy = "reject"
temppath = "/tmp"

[storage.s3]
endpoint_url = "http://minio:9000"
anon = false
client_kwargs = {region_name = "eu-west-1"}
config_kwargs = {retries = {max_attempts = 2}}
"""


def test_options_that_each_filesystem_takes_pass_the_check(tmp_path):
    site = _storage_site(tmp_path, GOOD_STORAGE)
    check_storage_options(site)
    assert {"username", "timeout"} <= accepted_storage_options("smb")
    assert {"look_for_keys", "key_filename", "temppath", "host_key_policy"} <= accepted_storage_options("sftp")
    assert {"endpoint_url", "client_kwargs", "key", "secret"} <= accepted_storage_options("s3")
    assert accepted_storage_options("file") == frozenset()


UNKNOWN_OPTIONS = {
    "smb typo": ('[storage.smb]\ntimout = 3\n', r"storage\.smb\.timout: 'timout' is not an option of smb:// "
                                               r"\(did you mean 'timeout'\? it takes .*username"),
    "env of an unknown option": ('[storage.sftp]\npasword_env = "P"\n',
                                 r"storage\.sftp\.pasword_env: 'pasword' is not an option of sftp:// "
                                 r"\(did you mean 'password'\?"),
    "paramiko's name for the host": ('[storage.sftp]\nhostname = "nas"\n',
                                     r"storage\.sftp\.hostname: 'hostname' is not an option of sftp://"),
    "s3 typo": ('[storage.s3]\nendpoint = "http://x"\n',
                r"storage\.s3\.endpoint: 'endpoint' is not an option of s3:// \(did you mean 'endpoint_url'\?"),
    "set by bimlabel": ('[storage.smb]\nskip_instance_cache = false\n',
                        r"storage\.smb\.skip_instance_cache: 'skip_instance_cache' is not an option of smb://"),
    "file takes none": ('[storage.file]\nauto_mkdir = true\n',
                        r"storage\.file\.auto_mkdir: file:// takes no storage options"),
}


@pytest.mark.parametrize("storage, message", UNKNOWN_OPTIONS.values(), ids=UNKNOWN_OPTIONS.keys())
def test_an_option_the_filesystem_does_not_take_is_a_value_error_naming_file_key_and_option(tmp_path, storage,
                                                                                             message):
    site = _storage_site(tmp_path, storage)
    protocol = storage.split("storage.", 1)[1].split("]", 1)[0]
    url = "/local/path" if protocol == "file" else f"{protocol}://host/folder"
    for check in (lambda: check_storage_options(site), lambda: storage_options_for(url, site, environ={"P": "x"})):
        with pytest.raises(ValueError) as caught:
            check()
        assert type(caught.value) is ValueError and str(caught.value).startswith(f"{site.path}: ")
        assert caught.match(message) and "\n" not in str(caught.value)


def test_a_missing_filesystem_package_is_the_pip_install_hint(tmp_path, monkeypatch):
    import sys

    site = _storage_site(tmp_path, '[storage.s3]\nendpoint_url = "http://x"\n')
    monkeypatch.delitem(sys.modules["fsspec.registry"]._registry, "s3", raising=False)
    monkeypatch.setitem(sys.modules, "s3fs", None)  # import s3fs raises ImportError
    expected = (rf"^{re.escape(str(site.path))}: storage\.s3: reading s3:// needs a package that is missing "
                r"\(pip install 'bimlabel\[s3\]'\)$")
    with pytest.raises(ValueError, match=expected):
        check_storage_options(site)
    with pytest.raises(ValueError, match=expected):
        storage_options_for("s3://bucket/x", site)
    assert storage_options_for("smb://nas/x", site) == {}  # another protocol is not held up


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
    assert _password_leaks("Wrong-" + smb_server.password, caplog, tmp_path) == []

    (folder / "secret.csv").write_text("not for the labeller")
    (folder / "secret.csv").chmod(0o000)  # smbd reads as the test user: access denied
    started = time.monotonic()
    with pytest.raises(StorageError, match=rf"^{re.escape(smb_server.url(folder.name, 'secret.csv'))}: "
                                           r"download refused: ") as caught:
        fetch_location(smb_server.url(folder.name, "secret.csv"), tmp_path / "secret.csv",
                       smb_server.storage_options())
    assert time.monotonic() - started < 2.0 and caught.value.kind == "permanent"
    assert not (tmp_path / "secret.csv").exists()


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
    photos = _photos(source, count=3, size=5_000)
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
