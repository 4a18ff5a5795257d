"""What the storage tests share: quick retry settings, random photos written to a folder, a site file
with a ``[storage.smb]`` table, and the checks that files arrived whole and no password leaked."""

from pathlib import Path

import numpy as np

from bimlabel_core.config.site import read_site

FAST = {"retries": 3, "backoff_s": (0.1, 0.2)}
"""Retry settings that keep failing tests quick."""


def write_photos(folder: Path, count: int = 5, size: int = 300_000, seed: int = 0) -> dict[str, bytes]:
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


def assert_same_files(dest: Path, photos: dict[str, bytes]) -> None:
    """Every photo is at `dest` with its bytes, and no temporary file is left."""
    for name, data in photos.items():
        assert (dest / name).read_bytes() == data, name
    assert sorted(p.name for p in dest.rglob(".*")) == []  # no temp files left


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


def site_for(tmp_path: Path, url: str, username: str = "labeler"):
    """A site file in `tmp_path` whose one observation has its photos at `url` (SITE_WITH_STORAGE)."""
    path = tmp_path / "site.toml"
    path.write_text(SITE_WITH_STORAGE.format(url=url, username=username))
    return read_site(path)


def password_leaks(password: str, caplog, dest: Path) -> list[str]:
    """The log records (by logger name) and the files below `dest` that hold `password`."""
    leaks = [r.name for r in caplog.records if password in r.getMessage() or password in str(r.exc_text)]
    leaks += [str(p) for p in dest.rglob("*") if p.is_file() and password.encode() in p.read_bytes()]
    return leaks
