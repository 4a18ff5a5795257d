"""Tests of bimlabel_core.cameras.pose_registration: an observation's cameras, computed once per inputs."""

import json
import shutil

import numpy as np
import pytest

from bimlabel_core.cameras import pose_registration
from bimlabel_core.cameras.poses import read_camera_table, reconstruction_files
from bimlabel_core.config.site import RegistrationSpec
from bimlabel_core.files.digests import file_digest


@pytest.fixture()
def lund_copy(shared_data, tmp_path):
    """The Lund model (29 images) in a folder the test may change."""
    folder = tmp_path / "sparse"
    shutil.copytree(shared_data / "sfm" / "lund" / "sparse" / "0", folder)
    return folder


@pytest.fixture()
def reads(monkeypatch):
    """The reconstructions the code under test reads (the real reader, counted)."""
    seen = []
    real = pose_registration.load_reconstruction

    def counting(path):
        seen.append(str(path))
        return real(path)

    monkeypatch.setattr(pose_registration, "load_reconstruction", counting)
    return seen


SCALED = RegistrationSpec("matrix", world_from_sfm=((2.0, 0.0, 0.0, 1.0), (0.0, 2.0, 0.0, 2.0), (0.0, 0.0, 2.0, 3.0),
                                                     (0.0, 0.0, 0.0, 1.0)))
IDENTITY = RegistrationSpec("identity")


def test_a_rerun_with_the_same_inputs_reads_the_summary_back_not_the_reconstruction(lund_copy, tmp_path, reads):
    folder = tmp_path / "obs"
    first = pose_registration.observation_cameras(lund_copy, SCALED, None, folder)
    table = (folder / "cameras.parquet").read_bytes()
    again = pose_registration.observation_cameras(lund_copy, SCALED, None, folder)
    assert reads == [str(lund_copy)]
    assert again == first
    assert len(first["images"]) == 29 and first["method"] == "matrix"
    assert [p.name for p in read_camera_table(folder / "cameras.parquet")] == first["images"]
    assert (folder / "cameras.parquet").read_bytes() == table
    assert json.loads((folder / "registration.json").read_text())["scale"] == pytest.approx(2.0)


def test_a_model_file_rewritten_with_the_same_bytes_is_not_a_change(lund_copy, tmp_path, reads):
    folder = tmp_path / "obs"
    pose_registration.observation_cameras(lund_copy, IDENTITY, None, folder)
    cameras = lund_copy / "cameras.bin"
    cameras.write_bytes(cameras.read_bytes())  # a new mtime, the same content
    pose_registration.observation_cameras(lund_copy, IDENTITY, None, folder)
    assert len(reads) == 1


@pytest.mark.parametrize("change", ["spec", "model files", "digest removed", "table removed"])
def test_any_changed_input_or_missing_output_reads_the_reconstruction_again(shared_data, lund_copy, tmp_path, reads,
                                                                             change):
    folder = tmp_path / "obs"
    first = pose_registration.observation_cameras(lund_copy, IDENTITY, None, folder)
    spec = IDENTITY
    if change == "spec":
        spec = SCALED
    elif change == "model files":  # the same model as text files
        for path in lund_copy.glob("*.bin"):
            path.unlink()
        shutil.copytree(shared_data / "sfm" / "lund" / "sparse_txt" / "0", lund_copy, dirs_exist_ok=True)
    elif change == "digest removed":
        (folder / "cameras.digest").unlink()
    else:
        (folder / "cameras.parquet").unlink()
    again = pose_registration.observation_cameras(lund_copy, spec, None, folder)
    assert len(reads) == 2
    assert again["images"] == first["images"]
    poses = read_camera_table(folder / "cameras.parquet")
    expected_scale = 2.0 if change == "spec" else 1.0
    assert json.loads((folder / "registration.json").read_text())["scale"] == pytest.approx(expected_scale)
    assert np.isfinite(np.stack([p.cam_from_world for p in poses])).all()


def test_a_failed_read_leaves_no_digest_so_the_next_run_reads_again(lund_copy, tmp_path, reads):
    folder = tmp_path / "obs"
    pose_registration.observation_cameras(lund_copy, IDENTITY, None, folder)
    points = lund_copy / "points3D.bin"
    points.write_bytes(points.read_bytes()[:9])  # truncated
    with pytest.raises(ValueError, match="sparse"):
        pose_registration.observation_cameras(lund_copy, IDENTITY, None, folder)
    assert not (folder / "cameras.digest").exists()


def _gcp_rows(shift_x_m):
    points = np.random.default_rng(0).uniform(-5, 5, (6, 3))
    return "name,x_sfm,y_sfm,z_sfm,x_world,y_world,z_world\n" + "".join(
        f"p{k},{a},{b},{c},{a + shift_x_m},{b},{c}\n" for k, (a, b, c) in enumerate(points))


def test_a_changed_control_point_file_is_a_changed_input(lund_copy, tmp_path, reads):
    gcp = tmp_path / "gcp.csv"
    gcp.write_text(_gcp_rows(1.0))
    spec = RegistrationSpec("gcp", gcp=str(gcp))
    folder = tmp_path / "obs"
    pose_registration.observation_cameras(lund_copy, spec, None, folder)
    pose_registration.observation_cameras(lund_copy, spec, None, folder)
    assert len(reads) == 1
    gcp.write_text(_gcp_rows(2.0))
    pose_registration.observation_cameras(lund_copy, spec, None, folder)
    assert len(reads) == 2
    world_from_sfm = json.loads((folder / "registration.json").read_text())["world_from_sfm"]
    assert world_from_sfm[0][3] == pytest.approx(2.0)


def test_the_registration_report_comes_back_as_registration_json_holds_it(lund_copy, tmp_path):
    folder = tmp_path / "obs"
    first = pose_registration.observation_cameras(lund_copy, SCALED, None, folder)
    again = pose_registration.observation_cameras(lund_copy, SCALED, None, folder)
    assert first["registration"] == again["registration"] == json.loads((folder / "registration.json").read_text())
    assert first["registration"]["scale"] == pytest.approx(2.0) and first["registration"]["method"] == "matrix"


@pytest.mark.parametrize(("spec", "as_written"), [
    (IDENTITY, "identity"),
    (SCALED, {"world_from_sfm": [[2.0, 0.0, 0.0, 1.0], [0.0, 2.0, 0.0, 2.0], [0.0, 0.0, 2.0, 3.0],
                                 [0.0, 0.0, 0.0, 1.0]]}),
    (RegistrationSpec("ifc_map_conversion"), {"ifc_map_conversion": True}),
], ids=["identity", "matrix", "ifc_map_conversion"])
def test_the_camera_digest_hashes_the_registration_as_the_site_file_writes_it(lund_copy, spec, as_written):
    """Caches of earlier runs (which hashed the site file's form of the registration) stay valid."""
    extra = json.dumps({"spec": as_written, "missing": [], "version": pose_registration.POSES_VERSION},
                       sort_keys=True, default=str)
    expected = file_digest(reconstruction_files(lund_copy), extra)
    assert pose_registration.observation_inputs_digest(lund_copy, spec) == expected


def test_the_camera_digest_of_control_points_hashes_their_file_and_its_path(lund_copy, tmp_path):
    gcp = tmp_path / "gcp.csv"
    gcp.write_text(_gcp_rows(1.0))
    extra = json.dumps({"spec": {"gcp": str(gcp)}, "missing": [], "version": pose_registration.POSES_VERSION},
                       sort_keys=True, default=str)
    expected = file_digest([*reconstruction_files(lund_copy), gcp], extra)
    assert pose_registration.observation_inputs_digest(lund_copy, RegistrationSpec("gcp", gcp=str(gcp))) == expected
