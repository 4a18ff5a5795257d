"""Tests of bimlabel_core.storage.options: the site's storage tables as fsspec options, secrets read from
the environment, options checked against each filesystem, the hint for a missing package."""

import re
from pathlib import Path

import pytest

from bimlabel_core.config.site import read_site
from bimlabel_core.storage.options import accepted_storage_options, check_storage_options, storage_options_for
from tests.bimlabel_core.storage.storage_cases import site_for


def test_storage_options_read_the_password_from_the_environment_only(tmp_path, monkeypatch):
    site = site_for(tmp_path, "smb://nas.example/photos/")
    monkeypatch.delenv("BIMLABEL_TEST_SMB_PASSWORD", raising=False)
    with pytest.raises(ValueError, match=r"site\.toml: storage\.smb\.password_env: environment variable "
                                         r"BIMLABEL_TEST_SMB_PASSWORD is not set"):
        storage_options_for(site.observations[0].images, site)
    assert storage_options_for(str(tmp_path / "photos"), site) == {}  # a local folder needs no secret
    monkeypatch.setenv("BIMLABEL_TEST_SMB_PASSWORD", "s3cret")
    options = storage_options_for(site.observations[0].images, site)
    assert options == {"username": "labeler", "password": "s3cret"}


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
