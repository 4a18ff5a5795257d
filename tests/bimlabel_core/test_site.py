"""Tests of bimlabel_core.site: a full site file parses; each kind of mistake names the file and key."""

import datetime as dt
import textwrap
from pathlib import Path

import pytest

from bimlabel_core.registration import registration_from_spec
from bimlabel_core.site import LabelSettings, RegistrationSpec, is_url, protocol_of, read_site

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
    assert fourth.registration.to_spec() == {"ifc_map_conversion": True}


def test_registration_specs_feed_registration_from_spec(tmp_path):
    site = read_site(_write(tmp_path, FULL_SITE))
    matrix = registration_from_spec(site.observations[2].registration.to_spec(), site.base_dir)
    assert matrix.method == "matrix" and matrix.scale == pytest.approx(2.0)
    assert registration_from_spec(site.observations[0].registration.to_spec()).method == "identity"


def test_optional_sections_fall_back_to_documented_defaults(tmp_path):
    site = read_site(_write(tmp_path, MINIMAL_SITE))
    assert site.ifc == (str(tmp_path / "site" / "model.ifc"),)
    assert site.schedule is None and site.categories is None and dict(site.storage) == {}
    assert site.labels == LabelSettings()
    assert (site.split.ratios, site.split.split_by, site.split.seed) == ((0.8, 0.1, 0.1), "image", 0)
    assert (site.render.backend, site.render.batch_size) == ("numba", 16)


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
                         r"observations\[0\]\.registration: 'magic' is not understood"),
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
