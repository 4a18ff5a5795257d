"""Tests of bimlabel_core.config.site: a full site file parses; each kind of mistake names the file and key."""

import datetime as dt
import re
import textwrap
from pathlib import Path

import pytest

from bimlabel_core.cameras.registration import registration_from_spec
from bimlabel_core.config.site import (
    DatasetConfig,
    LabelSettings,
    ModelConfig,
    RegistrationSpec,
    is_url,
    protocol_of,
    read_site,
)

FULL_SITE = """\
name = "schependomlaan"
ifc = ["models/a.ifczip", "models/b.ifc"]
schedule = "schedule.csv"
categories = "categories.toml"

[storage.smb]
host = "nas.example"
username = "labeler"
password_env = "BIMLABEL_SMB_PASSWORD"

[labels]
min_visible_px = 50
min_visib_fract = 0.2

[split]
ratios = [0.7, 0.2, 0.1]
split_by = "observation"
seed = 3

[render]
backend = "reference"
batch_size = 4

[[observations]]
date = 2015-06-26
images = "smb://nas.example/photos/2015-06-26/"
reconstruction = "sfm/2015-06-26/sparse/0"
as_built = "as_built/2015-06-26.csv"
registration = "identity"

[[observations]]
date = "2015-07-03"
images = "photos/2015-07-03"
reconstruction = "file:///data/sfm/2015-07-03"
registration = {gcp = "gcp.csv"}

[[observations]]
date = 2015-07-10
images = "s3://bucket/2015-07-10/"
reconstruction = "../elsewhere/sfm"
registration = {world_from_sfm = [[2, 0, 0, 1], [0, 2, 0, 2], [0, 0, 2, 3], [0, 0, 0, 1]]}

[[observations]]
date = 2015-07-17
images = "photos/2015-07-17"
reconstruction = "sfm/2015-07-17"
registration = {ifc_map_conversion = true}
"""

MINIMAL_SITE = """\
name = "mini"
ifc = "model.ifc"

[[observations]]
date = 2015-06-26
images = "photos"
reconstruction = "sfm"
registration = "identity"
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "site" / "site.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(textwrap.dedent(text))
    return path


def test_a_full_site_file_parses_with_paths_relative_to_it(tmp_path):
    path = _write(tmp_path, FULL_SITE)
    site = read_site(path)
    base = path.parent
    assert site.path == path and site.base_dir == base
    assert site.name == "schependomlaan"
    assert site.ifc == (str(base / "models/a.ifczip"), str(base / "models/b.ifc"))
    assert site.schedule == str(base / "schedule.csv") and site.categories == str(base / "categories.toml")
    assert dict(site.storage["smb"].options) == {"host": "nas.example", "username": "labeler"}
    assert dict(site.storage["smb"].secret_env) == {"password": "BIMLABEL_SMB_PASSWORD"}
    assert (site.labels.min_visible_px, site.labels.min_visib_fract, site.labels.segmentation_format) == (
        50, 0.2, "rle")
    assert (site.split.ratios, site.split.split_by, site.split.seed) == ((0.7, 0.2, 0.1), "observation", 3)
    assert (site.render.backend, site.render.batch_size) == ("reference", 4)

    first, second, third, fourth = site.observations
    assert first.date == dt.date(2015, 6, 26) and second.date == dt.date(2015, 7, 3)
    assert first.images == "smb://nas.example/photos/2015-06-26/"
    assert first.reconstruction == str(base / "sfm/2015-06-26/sparse/0")
    assert first.as_built == str(base / "as_built/2015-06-26.csv") and second.as_built is None
    assert first.registration == RegistrationSpec("identity")
    assert second.images == str(base / "photos/2015-07-03")
    assert second.reconstruction == "file:///data/sfm/2015-07-03"
    assert second.registration == RegistrationSpec("gcp", gcp=str(base / "gcp.csv"))
    assert third.reconstruction == str(tmp_path / "elsewhere/sfm")
    assert third.registration.method == "matrix"
    assert third.registration.world_from_sfm[0] == (2.0, 0.0, 0.0, 1.0)
    assert fourth.registration == RegistrationSpec("ifc_map_conversion")


def test_gps_registration_parses_with_its_default_or_given_tolerance(tmp_path):
    site = read_site(_write(tmp_path, _site(registration='{gps = "exif"}')))
    assert site.observations[0].registration == RegistrationSpec("gps", tolerance_m=0.2)
    site = read_site(_write(tmp_path, _site(registration='{gps = "exif", tolerance_m = 8}')))
    assert site.observations[0].registration == RegistrationSpec("gps", tolerance_m=8.0)


def test_registration_specs_feed_registration_from_spec(tmp_path):
    site = read_site(_write(tmp_path, FULL_SITE))
    matrix = registration_from_spec(site.observations[2].registration)
    assert matrix.method == "matrix" and matrix.scale == pytest.approx(2.0)
    assert registration_from_spec(site.observations[0].registration).method == "identity"


@pytest.mark.parametrize(("method", "parts"), [
    ("sfm", {}), ("gcp", {}), ("identity", {"gcp": "/a.csv"}), ("matrix", {}),
    ("ifc_map_conversion", {"world_from_sfm": ((1.0,),)}), ("identity", {"tolerance_m": 1.0}),
])
def test_a_registration_record_holds_exactly_the_parts_of_its_method(method, parts):
    with pytest.raises(ValueError, match=f"registration (method )?{method!r}"):
        RegistrationSpec(method, **parts)


def test_optional_sections_fall_back_to_documented_defaults(tmp_path):
    site = read_site(_write(tmp_path, MINIMAL_SITE))
    assert site.ifc == (str(tmp_path / "site" / "model.ifc"),)
    assert site.schedule is None and site.categories is None and dict(site.storage) == {}
    assert site.labels == LabelSettings()
    assert (site.split.ratios, site.split.split_by, site.split.seed) == ((0.8, 0.1, 0.1), "image", 0)
    assert (site.render.backend, site.render.batch_size) == ("numba", 16)


@pytest.mark.parametrize("occlusion", ["none", "points", "multiview"])
def test_the_occlusion_methods_parse(tmp_path, occlusion):
    site = read_site(_write(tmp_path, _site(tail=f'[labels]\nocclusion = "{occlusion}"\n')))
    assert site.labels.occlusion == occlusion and LabelSettings().occlusion == "none"


def test_pose_refinement_is_off_unless_asked_for(tmp_path):
    assert read_site(_write(tmp_path, MINIMAL_SITE)).poses.refine == "none"
    assert read_site(_write(tmp_path, _site(tail='[poses]\nrefine = "icp"\n'))).poses.refine == "icp"


def test_observations_for_selects_dates_in_file_order_and_names_an_unknown_date(tmp_path):
    site = read_site(_write(tmp_path, FULL_SITE))
    assert site.observations_for(None) == site.observations
    chosen = site.observations_for(["2015-07-10", "2015-06-26"])
    assert [o.date.isoformat() for o in chosen] == ["2015-06-26", "2015-07-10"]
    with pytest.raises(ValueError, match=r"site\.toml: date 2016-01-01 is not an observation.*2015-06-26"):
        site.observations_for(["2016-01-01"])
    with pytest.raises(ValueError, match="date 'June' is not a date"):
        site.observations_for(["June"])


OBSERVATION = """
[[observations]]
date = {date}
images = "photos"
reconstruction = "sfm"
registration = {registration}
"""


def _site(head: str = 'name = "mini"\nifc = "model.ifc"\n', date: str = "2015-06-26",
          registration: str = '"identity"', tail: str = "") -> str:
    return head + OBSERVATION.format(date=date, registration=registration) + tail


HEAD = 'name = "mini"\nifc = "model.ifc"\n'
MATRIX_3X4 = "{world_from_sfm = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]}"
SHEARED = "{world_from_sfm = [[1, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}"
BAD_SITES = {
    "bad name": (_site(head='name = "Schependomlaan 2"\nifc = "a.ifc"\n'), r"name: 'Schependomlaan 2' must"),
    "missing ifc": (_site(head='name = "mini"\n'), r"ifc: is missing"),
    "empty ifc list": (_site(head='name = "mini"\nifc = []\n'), r"ifc: expected one or more"),
    "bad date": (_site(date='"June"'), r"observations\[0\]\.date: 'June' is not a date"),
    "impossible date": (_site(date='"2015-02-30"'), r"observations\[0\]\.date: '2015-02-30' is not a date"),
    "duplicate date": (_site() + OBSERVATION.format(date="2015-06-26", registration='"identity"'),
                       r"observations\[1\]\.date: 2015-06-26 is already the date of observations\[0\]"),
    "unknown key": (_site(head=HEAD + 'shedule = "s.csv"\n'),
                    r"shedule: unknown key \(did you mean 'schedule'\?"),
    "unknown observation key": (_site(tail='imgaes = "x"\n'), r"observations\[0\]\.imgaes: unknown key"),
    "inline password": (_site(tail='[storage.smb]\nhost = "nas"\npassword = "hunter2"\n'),
                        r"storage\.smb\.password: secrets are not read from the site file; write "
                        r"password_env"),
    "password in a URL": (_site(head='name = "mini"\nifc = "smb://me:hunter2@nas/models/a.ifc"\n'),
                          r"ifc\[0\]: the URL contains a password"),
    "bad registration": (_site(registration='"magic"'),
                         r"observations\[0\]\.registration: 'magic' is not understood; expected 'identity', "
                         r"\{gcp = \"gcp\.csv\"\}, \{world_from_sfm = \[\[4x4\]\]\}, \{ifc_map_conversion = true\} or "
                         r"\{gps = \"exif\"\} \(optionally with tolerance_m = 0\.2\)"),
    "gps from elsewhere": (_site(registration='{gps = "rinex"}'),
                           r"observations\[0\]\.registration\.gps: 'rinex' is not understood; the GPS positions "
                           r"come from \"exif\""),
    "negative gps tolerance": (_site(registration='{gps = "exif", tolerance_m = -1}'),
                               r"observations\[0\]\.registration\.tolerance_m: expected a positive number"),
    "gps with an extra key": (_site(registration='{gps = "exif", crs = "EPSG:4326"}'),
                              r"observations\[0\]\.registration: \{'gps': 'exif', 'crs': 'EPSG:4326'\} is not "
                              r"understood"),
    "registration with an extra key": (_site(registration='{gcp = "a.csv", extra = 1}'),
                                       r"observations\[0\]\.registration: \{'gcp': 'a\.csv', 'extra': 1\} is not "
                                       r"understood"),
    "map conversion turned off": (_site(registration="{ifc_map_conversion = false}"),
                                  r"observations\[0\]\.registration: \{'ifc_map_conversion': False\} is not "
                                  r"understood"),
    "3x4 matrix": (_site(registration=MATRIX_3X4),
                   r"observations\[0\]\.registration\.world_from_sfm: expected a 4x4 matrix .*got 3 rows"),
    "sheared matrix": (_site(registration=SHEARED),
                       r"observations\[0\]\.registration\.world_from_sfm: not a similarity"),
    "missing registration": (_site().replace('registration = "identity"\n', ""),
                             r"observations\[0\]\.registration: is missing"),
    "unknown protocol": (_site(tail='[storage.ftp]\nhost = "x"\n'), r"storage\.ftp: unknown key"),
    "unsupported URL scheme": (_site(head='name = "mini"\nifc = "http://x/a.ifc"\n'),
                               r"ifc\[0\]: URL scheme 'http' is not supported"),
    "ratios not summing to 1": (_site(tail="[split]\nratios = [0.5, 0.2, 0.1]\n"), r"split\.ratios: exp"),
    "unknown backend": (_site(tail='[render]\nbackend = "vulkan"\n'), r"render\.backend: 'vulkan' is not"),
    "zero batch": (_site(tail="[render]\nbatch_size = 0\n"), r"render\.batch_size: expected an integer >= 1"),
    "bad fraction": (_site(tail="[labels]\nmin_visib_fract = 1.5\n"), r"labels\.min_visib_fract: expected"),
    "unknown refinement": (_site(tail='[poses]\nrefine = "bundle"\n'),
                           r"poses\.refine: 'bundle' is not one of none, icp"),
    "unknown occlusion": (_site(tail='[labels]\nocclusion = "depth"\n'),
                          r"labels\.occlusion: 'depth' is not one of none, points, multiview"),
    "no observations": (HEAD + "observations = []\n", r"observations: expected one or more"),
    "not TOML": ("name = \n", r"not valid TOML"),
}


@pytest.mark.parametrize("text, message", BAD_SITES.values(), ids=BAD_SITES.keys())
def test_a_bad_site_file_is_refused_naming_the_file_and_the_key(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(ValueError) as caught:
        read_site(path)
    assert str(caught.value).startswith(f"{path}: ")
    assert caught.match(message)
    assert "hunter2" not in str(caught.value)


def test_a_missing_site_file_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match=r"nope\.toml: site file not found"):
        read_site(tmp_path / "nope.toml")


def test_locations_tell_urls_from_local_paths():
    assert is_url("smb://nas/photos") and is_url("file:///tmp/x") and not is_url("photos/2015")
    assert protocol_of("SMB://nas/photos") == "smb" and protocol_of("/data/photos") == "file"


# --- storage secrets at any depth ------------------------------------------------------------------


def _storage_site(tmp_path: Path, table: str) -> Path:
    return _write(tmp_path, _site(tail=textwrap.dedent(table)))


SECRETS_AT_DEPTH = {
    "session_token": ('[storage.s3]\nsession_token = "hunter2"\n', "storage.s3.session_token", "session_token"),
    "nested secret key": ('[storage.s3]\nclient_kwargs = {aws_secret_access_key = "hunter2"}\n',
                          "storage.s3.client_kwargs.aws_secret_access_key", "aws_secret_access_key"),
    "two tables deep": ('[storage.s3.config_kwargs.proxies_config]\nproxy_client_key = "hunter2"\n',
                        "storage.s3.config_kwargs.proxies_config.proxy_client_key", "proxy_client_key"),
    "key_filename": ('[storage.sftp]\nkey_filename = "/home/me/.ssh/id_hunter2"\n', "storage.sftp.key_filename",
                     "key_filename"),
    "upper case": ('[storage.smb]\nPassWord = "hunter2"\n', "storage.smb.PassWord", "PassWord"),
    "inside a secret table": ('[storage.s3]\ntoken = {value = "hunter2"}\n', "storage.s3.token.value", "value"),
    "a list": ('[storage.sftp]\npassphrase = ["hunter2"]\n', "storage.sftp.passphrase", "passphrase"),
}


@pytest.mark.parametrize("table, key, name", SECRETS_AT_DEPTH.values(), ids=SECRETS_AT_DEPTH.keys())
def test_a_secret_option_at_any_depth_is_refused_naming_its_dotted_key(tmp_path, table, key, name):
    path = _storage_site(tmp_path, table)
    with pytest.raises(ValueError) as caught:
        read_site(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: {key}: secrets are not read from the site file; write {name}_env = ")
    assert "set that environment variable" in message and "hunter2" not in message


def test_env_names_at_any_depth_are_kept_by_dotted_path_and_true_false_is_no_secret(tmp_path):
    path = _storage_site(tmp_path, """\
        [storage.s3]
        endpoint_url = "http://minio:9000"
        key_env = "AWS_KEY"
        client_kwargs = {region_name = "eu-west-1", aws_secret_access_key_env = "AWS_SECRET"}

        [storage.sftp]
        look_for_keys = false
        password_env = "SFTP_PASSWORD"
        """)
    site = read_site(path)
    s3 = site.storage["s3"]
    assert dict(s3.secret_env) == {"key": "AWS_KEY", "client_kwargs.aws_secret_access_key": "AWS_SECRET"}
    assert s3.options["endpoint_url"] == "http://minio:9000"
    assert dict(s3.options["client_kwargs"]) == {"region_name": "eu-west-1"}
    assert dict(site.storage["sftp"].options) == {"look_for_keys": False}
    assert dict(site.storage["sftp"].secret_env) == {"password": "SFTP_PASSWORD"}
    with pytest.raises(TypeError):
        s3.options["client_kwargs"]["region_name"] = "elsewhere"  # frozen at every depth


BAD_STORAGE = {
    "direct and env at depth": ('[storage.s3]\nclient_kwargs = {region_name = "x", region_name_env = "R"}\n',
                                r"storage\.s3\.client_kwargs\.region_name: given both directly and as "
                                r"region_name_env"),
    "bad variable at depth": ('[storage.s3]\nclient_kwargs = {aws_secret_access_key_env = "not a name"}\n',
                              r"storage\.s3\.client_kwargs\.aws_secret_access_key_env: expected an "
                              r"environment variable name"),
    "dotted option name": ('[storage.smb]\n"a.b" = 1\n', r"storage\.smb\.a\.b: an option name must not"),
}


@pytest.mark.parametrize("table, message", BAD_STORAGE.values(), ids=BAD_STORAGE.keys())
def test_bad_storage_tables_are_refused_naming_the_key(tmp_path, table, message):
    path = _storage_site(tmp_path, table)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {message}"):
        read_site(path)


# --- [dataset] and [model] ---------------------------------------------------------------------------


def test_dataset_and_model_settings_default_and_parse(tmp_path):
    site = read_site(_write(tmp_path, MINIMAL_SITE))
    assert site.dataset == DatasetConfig(photos="copy", yolo=False, keep_empty_categories=False)
    assert site.model == ModelConfig(ifczip_max_bytes=4096 * 2**20, ifczip_max_ratio=200.0)
    site = read_site(_write(tmp_path, _site(tail='[dataset]\nphotos = "symlink"\nyolo = true\n'
                                                 'keep_empty_categories = true\n\n'
                                                 '[model]\nifczip_max_mb = 12\nifczip_max_ratio = 50\n')))
    assert site.dataset == DatasetConfig(photos="symlink", yolo=True, keep_empty_categories=True)
    assert site.model.ifczip_max_bytes == 12 * 2**20 and site.model.ifczip_max_ratio == 50.0
    assert isinstance(site.model.ifczip_max_ratio, float)


BAD_SETTINGS = {
    "hard links": ('[dataset]\nphotos = "hardlink"\n', r"dataset\.photos: 'hardlink' is not one of copy, symlink"),
    "unknown dataset key": ('[dataset]\nyollo = true\n', r"dataset\.yollo: unknown key.*yolo"),
    "yolo as text": ('[dataset]\nyolo = "yes"\n', r"dataset\.yolo: 'yes' is not true or false"),
    "keep as number": ('[dataset]\nkeep_empty_categories = 1\n', r"dataset\.keep_empty_categories: 1 is not true"),
    "zero MiB": ("[model]\nifczip_max_mb = 0\n", r"model\.ifczip_max_mb: expected an integer >= 1, got 0"),
    "MiB as text": ('[model]\nifczip_max_mb = "4 GB"\n', r"model\.ifczip_max_mb: expected an integer >= 1"),
    "fractional ratio": ("[model]\nifczip_max_ratio = 0.5\n", r"model\.ifczip_max_ratio: expected an integer"),
    "boolean ratio": ("[model]\nifczip_max_ratio = true\n", r"model\.ifczip_max_ratio: expected an integer"),
    "misspelt model key": ("[model]\nifczip_max_mib = 3\n",
                           r"model\.ifczip_max_mib: unknown key \(did you mean 'ifczip_max_mb'\?"),
    "model not a table": ('model = "big"\n', r"model: expected a table"),
}


@pytest.mark.parametrize("tail, message", BAD_SETTINGS.values(), ids=BAD_SETTINGS.keys())
def test_bad_dataset_and_model_settings_name_the_key(tmp_path, tail, message):
    text = _site(tail=tail) if not tail.startswith("model =") else tail + _site()
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: {message}"):
        read_site(path)


@pytest.mark.parametrize("table", ['client_kwargs = {x = [{aws_secret_access_key = "abc"}]}',
                                   '[[storage.s3.client_kwargs.y]]\napi_token = "abc"'])
def test_secrets_inside_arrays_of_tables_are_refused(tmp_path, table):
    path = tmp_path / "site.toml"
    head = ('name = "s"\nifc = ["m.ifc"]\n[[observations]]\ndate = 2026-01-01\nimages = "p"\n'
            'reconstruction = "r"\nregistration = "identity"\n')
    path.write_text(head + ("[storage.s3]\n" + table if table.startswith("client") else "[storage.s3]\n" + table)
                    + "\n")
    with pytest.raises(ValueError, match=r"site.toml: storage\.s3\.client_kwargs\..*(aws_secret_access_key|api_token)"):
        read_site(path)


def test_a_site_file_that_is_not_utf8_is_one_line_naming_it(tmp_path):
    path = tmp_path / "site.toml"
    path.write_bytes(b'name = "s"\n# \xff\xfe\n')
    with pytest.raises(ValueError, match=rf"^{path}: not UTF-8 text"):
        read_site(path)
