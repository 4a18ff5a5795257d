"""Tests of the site file's [cache] table (bimlabel_core.config.site.CacheSettings)."""

import re
import textwrap
from pathlib import Path

import pytest

from bimlabel_core.config.site import CacheSettings, read_site
from tests.bimlabel_core.config.test_site import MINIMAL_SITE


def _write(tmp_path: Path, tail: str = "") -> Path:
    path = tmp_path / "site" / "site.toml"
    path.parent.mkdir(exist_ok=True)
    top_level = tail.startswith("cache =")  # a top-level key goes before the tables
    path.write_text(textwrap.dedent(tail) + "\n" + MINIMAL_SITE if top_level else MINIMAL_SITE + "\n" + tail)
    return path


def test_without_a_cache_table_the_folder_is_left_to_the_environment_and_the_limit_is_20_gb(tmp_path):
    site = read_site(_write(tmp_path))
    assert site.cache == CacheSettings(folder=None, size_limit_gb=20.0)
    assert site.cache.size_limit_bytes == 20 * 10**9


def test_the_cache_folder_is_relative_to_the_site_file_and_the_limit_may_be_a_fraction(tmp_path):
    site = read_site(_write(tmp_path, '[cache]\nfolder = "../caches/bimlabel"\nsize_limit_gb = 0.5\n'))
    assert site.cache.folder == str(tmp_path / "caches" / "bimlabel")
    assert site.cache.size_limit_gb == 0.5 and site.cache.size_limit_bytes == 500_000_000


def test_an_absolute_cache_folder_and_a_whole_number_limit_are_kept(tmp_path):
    site = read_site(_write(tmp_path, f'[cache]\nfolder = "{tmp_path / "c"}"\nsize_limit_gb = 3\n'))
    assert site.cache.folder == str(tmp_path / "c")
    assert site.cache.size_limit_gb == 3.0 and isinstance(site.cache.size_limit_gb, float)


BAD_CACHE = {
    "a URL": ('[cache]\nfolder = "smb://nas/cache"\n', r"cache\.folder: expected a local folder, got 'smb://nas/cache'"),
    "an s3 URL": ('[cache]\nfolder = "s3://bucket/x"\n', r"cache\.folder: expected a local folder"),
    "a number": ("[cache]\nfolder = 3\n", r"cache\.folder: expected a local folder, got 3"),
    "an empty folder": ('[cache]\nfolder = ""\n', r"cache\.folder: expected a path or URL, got ''"),
    "zero GB": ("[cache]\nsize_limit_gb = 0\n", r"cache\.size_limit_gb: expected a positive number of GB, got 0"),
    "negative GB": ("[cache]\nsize_limit_gb = -1.5\n", r"cache\.size_limit_gb: expected a positive number"),
    "GB as text": ('[cache]\nsize_limit_gb = "20 GB"\n', r"cache\.size_limit_gb: expected a positive number"),
    "boolean GB": ("[cache]\nsize_limit_gb = true\n", r"cache\.size_limit_gb: expected a positive number"),
    "infinite GB": ("[cache]\nsize_limit_gb = inf\n", r"cache\.size_limit_gb: expected a positive number"),
    "misspelt key": ("[cache]\nsize_limit = 3\n",
                     r"cache\.size_limit: unknown key \(did you mean 'size_limit_gb'\?"),
    "cache not a table": ('cache = "~/.cache"\n', r"cache: expected a table"),
}


@pytest.mark.parametrize("tail, message", BAD_CACHE.values(), ids=BAD_CACHE.keys())
def test_a_bad_cache_table_is_refused_naming_the_file_and_the_key(tmp_path, tail, message):
    path = _write(tmp_path, tail)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {message}"):
        read_site(path)
