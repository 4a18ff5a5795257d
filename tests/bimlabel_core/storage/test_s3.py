"""Photos and inputs on S3 through fsspec (s3fs), against moto's S3 server on 127.0.0.1 (a real HTTP S3 endpoint)."""

import json
import socket

import pytest

from bimlabel_core.storage.inputs import fetch_location, fingerprint_path
from bimlabel_core.storage.photos import RemoteFile, fetch_files, list_images

FAST = {"retries": 2, "backoff_s": (0.1, 0.2)}


@pytest.fixture(scope="module")
def s3_server():
    from moto.server import ThreadedMotoServer

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    yield {"endpoint_url": f"http://127.0.0.1:{port}", "key": "testing", "secret": "testing-secret"}
    server.stop()


@pytest.fixture
def bucket(s3_server, monkeypatch):
    import s3fs

    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    fs = s3fs.S3FileSystem(skip_instance_cache=True, **s3_server)
    if not fs.exists("photos-bucket"):
        fs.mkdir("photos-bucket")
    photos = {f"2026-06-15/IMG_{k:03d}.jpg": bytes([k]) * (50_000 + k) for k in range(5)}
    photos["2026-06-15/cam1/IMG_100.JPG"] = b"\xff" * 70_000
    for name, data in photos.items():
        fs.pipe(f"photos-bucket/{name}", data)
    fs.pipe("photos-bucket/2026-06-15/notes.txt", b"not a photo")
    return photos


def test_photos_on_s3_are_listed_fetched_once_and_a_missing_one_fails_alone(s3_server, bucket, tmp_path):
    url = "s3://photos-bucket/2026-06-15"
    files = list_images(url, s3_server, **FAST)
    expected = {name.split("/", 1)[1]: len(data) for name, data in bucket.items()}
    assert {f.name: f.size for f in files} == expected
    report = fetch_files(files, url, tmp_path / "dest", s3_server, **FAST)
    assert report.failed == () and sorted(report.fetched) == sorted(expected)
    for name, data in bucket.items():
        assert (tmp_path / "dest" / name.split("/", 1)[1]).read_bytes() == data
    again = fetch_files(files, url, tmp_path / "dest", s3_server, **FAST)
    assert again.fetched == () and again.bytes_fetched == 0
    missing = fetch_files([RemoteFile("IMG_999.jpg", 10)], url, tmp_path / "dest", s3_server, **FAST)
    assert [name for name, _ in missing.failed] == ["IMG_999.jpg"]


def test_a_missing_bucket_or_folder_and_an_unreachable_endpoint_are_one_line_errors(s3_server, bucket):
    for url in ("s3://no-such-bucket/photos", "s3://photos-bucket/no-such-folder"):
        with pytest.raises(ValueError, match=rf"^{url}: folder not found"):
            list_images(url, s3_server, **FAST)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    options = {**s3_server, "endpoint_url": f"http://127.0.0.1:{port}",
               "config_kwargs": {"retries": {"max_attempts": 1}}}
    with pytest.raises(ValueError) as caught:
        list_images("s3://photos-bucket/2026-06-15", options, **FAST)
    message = str(caught.value)
    assert message.startswith("s3://photos-bucket/2026-06-15: ") and "\n" not in message
    assert "testing-secret" not in message


def test_an_s3_object_and_prefix_are_revalidated_by_etag(s3_server, bucket, tmp_path):
    import s3fs

    fs = s3fs.S3FileSystem(skip_instance_cache=True, **s3_server)
    fs.pipe("photos-bucket/inputs/as_built.csv", b"GlobalId,status\nA,built\n")
    url, dest = "s3://photos-bucket/inputs/as_built.csv", tmp_path / "as_built.csv"
    fetch_location(url, dest, s3_server, **FAST)
    assert "ETag" in json.loads(fingerprint_path(dest).read_text())["entries"][0]["version"]
    before = dest.stat()
    fetch_location(url, dest, s3_server, **FAST)
    assert (dest.stat().st_ino, dest.stat().st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    fs.pipe("photos-bucket/inputs/as_built.csv", b"GlobalId,status\nA,bui1t\n")  # the same size
    fetch_location(url, dest, s3_server, **FAST)
    assert dest.read_bytes() == b"GlobalId,status\nA,bui1t\n"

    folder = tmp_path / "photos"
    fetch_location("s3://photos-bucket/2026-06-15", folder, s3_server, **FAST)
    assert {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*") if p.is_file()} == {
        **{name.split("/", 1)[1]: data for name, data in bucket.items()}, "notes.txt": b"not a photo"}
