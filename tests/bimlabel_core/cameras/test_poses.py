"""Tests of bimlabel_core.cameras.poses: reading COLMAP models, skipping bad images, frames, camera tables."""

import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from bimlabel_core.cameras import poses
from bimlabel_core.cameras.camera_models import Camera, world_to_pixels
from bimlabel_core.geometry.similarity import similarity_matrix


@pytest.fixture(scope="module")
def lund_binary(shared_data):
    return shared_data / "sfm" / "lund" / "sparse" / "0"


@pytest.fixture(scope="module")
def lund_text(shared_data):
    return shared_data / "sfm" / "lund" / "sparse_txt" / "0"


@pytest.fixture(scope="module")
def lund(lund_binary):
    return poses.load_reconstruction(lund_binary)


def _assert_same_poses(a: poses.PoseSet, b: poses.PoseSet, atol: float) -> None:
    assert [i.name for i in a.images] == [i.name for i in b.images]
    for image_a, image_b in zip(a.images, b.images, strict=True):
        assert (image_a.camera.model, image_a.camera.width, image_a.camera.height) == (
            image_b.camera.model,
            image_b.camera.width,
            image_b.camera.height,
        )
        np.testing.assert_allclose(image_a.camera.params, image_b.camera.params, rtol=0, atol=atol)
        np.testing.assert_allclose(image_a.cam_from_world, image_b.cam_from_world, rtol=0, atol=atol)
    np.testing.assert_allclose(a.points_sfm, b.points_sfm, rtol=0, atol=atol)


def test_lund_model_has_its_29_images_and_sparse_points(lund):
    assert len(lund.images) == 29 and lund.skipped == ()
    assert [i.name for i in lund.images] == sorted(i.name for i in lund.images)
    assert lund.images[0].camera.model == "SIMPLE_RADIAL"
    assert (lund.images[0].camera.width, lund.images[0].camera.height) == (1024, 768)
    assert lund.points_sfm.shape == (1899, 3) and lund.points_sfm.dtype == np.float64
    assert lund.point_track_lengths.sum() == 7079  # num_observations in COLMAP's summary
    assert lund.mean_reprojection_error_px == pytest.approx(0.706385, abs=1e-6)
    np.testing.assert_array_equal(lund.world_from_sfm, np.eye(4))


def test_binary_and_text_models_give_the_same_cameras_and_poses(lund, lund_text):
    _assert_same_poses(lund, poses.load_reconstruction(lund_text), atol=1e-9)


def test_the_pre_3_12_text_layout_without_rigs_and_frames_reads_the_same(lund, lund_text, tmp_path):
    # images.txt has the same format before and after 3.12; old models simply lack rigs.txt/frames.txt.
    for stem in poses.MODEL_FILES:
        shutil.copy(lund_text / f"{stem}.txt", tmp_path / f"{stem}.txt")
    _assert_same_poses(lund, poses.load_reconstruction(tmp_path), atol=1e-9)


def test_the_pre_3_12_binary_layout_without_rigs_and_frames_reads_the_same(lund, lund_binary, tmp_path):
    pycolmap.Reconstruction(str(lund_binary)).write_binary(str(tmp_path))
    (tmp_path / "rigs.bin").unlink()
    (tmp_path / "frames.bin").unlink()
    _assert_same_poses(lund, poses.load_reconstruction(tmp_path), atol=0)


def test_a_missing_images_file_names_the_folder_and_the_file(lund_binary, tmp_path):
    for path in lund_binary.iterdir():
        if path.name != "images.bin":
            shutil.copy(path, tmp_path / path.name)
    with pytest.raises(ValueError, match=rf"{tmp_path}: reconstruction folder has no images\.bin"):
        poses.load_reconstruction(tmp_path)


def test_a_missing_folder_or_empty_folder_is_refused(tmp_path):
    with pytest.raises(ValueError, match="reconstruction folder does not exist"):
        poses.load_reconstruction(tmp_path / "nope")
    with pytest.raises(ValueError, match=r"has no cameras\.txt \(nor cameras\.bin\)"):
        poses.load_reconstruction(tmp_path)


def test_an_image_with_a_missing_camera_makes_the_reader_fail_naming_the_folder(lund_text, tmp_path):
    # COLMAP's reader itself refuses a dangling camera id, so the whole model fails, loudly.
    for stem in poses.MODEL_FILES:
        shutil.copy(lund_text / f"{stem}.txt", tmp_path / f"{stem}.txt")
    lines = (tmp_path / "images.txt").read_text().splitlines()
    first = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    fields = lines[first].split()
    fields[8] = "99"
    lines[first] = " ".join(fields)
    (tmp_path / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=rf"{tmp_path}: pycolmap cannot read the reconstruction"):
        poses.load_reconstruction(tmp_path)


def _small_reconstruction(names_and_poses):
    """A pycolmap model with one PINHOLE camera and an image (with a trivial frame) per entry."""
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 500.0, 640, 480)
    reconstruction.add_camera_with_trivial_rig(camera)
    for image_id, (name, pose) in enumerate(names_and_poses, start=1):
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        if pose is None:
            reconstruction.add_image_with_trivial_frame(image)
        else:
            reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pose))
    return reconstruction


IDENTITY_POSE = np.hstack([np.eye(3), np.zeros((3, 1))])
NAN_POSE = IDENTITY_POSE + np.array([[0, 0, 0, np.nan], [0, 0, 0, 0], [0, 0, 0, 0]])


def test_bad_images_are_skipped_and_listed_while_the_rest_load(tmp_path):
    entries = [
        ("a.jpg", IDENTITY_POSE),
        ("../x.jpg", IDENTITY_POSE),
        ("/abs.jpg", IDENTITY_POSE),
        ("nan.jpg", NAN_POSE),
        ("sub/dir/b.jpg", IDENTITY_POSE),
    ]
    _small_reconstruction(entries).write_binary(str(tmp_path))
    loaded = poses.load_reconstruction(tmp_path)
    assert [i.name for i in loaded.images] == ["a.jpg", "sub/dir/b.jpg"]
    assert loaded.skipped == (
        ("../x.jpg", "image name has a '..' component"),
        ("/abs.jpg", "absolute image name"),
        ("nan.jpg", "non-finite pose"),
    )
    assert loaded.points_sfm.shape == (0, 3)


def test_unregistered_images_are_skipped_as_not_registered():
    # pycolmap's writers drop unregistered images, so this is checked on the in-memory model.
    reconstruction = _small_reconstruction([("a.jpg", IDENTITY_POSE), ("later.jpg", None)])
    loaded = poses.pose_set_from_reconstruction(reconstruction, source="memory")
    assert [i.name for i in loaded.images] == ["a.jpg"]
    assert loaded.skipped == (("later.jpg", "not registered"),)
    with pytest.raises(ValueError, match="memory: image 'later.jpg': it was skipped: not registered"):
        loaded.by_name("later.jpg")


def test_images_of_an_unusable_camera_are_skipped_with_the_model_named():
    reconstruction = _small_reconstruction([("a.jpg", IDENTITY_POSE)])
    camera = reconstruction.cameras[1]
    camera.params = [0.0, 0.0, 320.0, 240.0]
    loaded = poses.pose_set_from_reconstruction(reconstruction)
    assert loaded.images == ()
    assert loaded.skipped == (("a.jpg", "camera 1: PINHOLE camera: fx/fy must be > 0, got [0.0, 0.0]"),)


def test_an_unknown_camera_model_in_a_text_model_fails_naming_the_folder(lund_text, tmp_path):
    for stem in poses.MODEL_FILES:
        shutil.copy(lund_text / f"{stem}.txt", tmp_path / f"{stem}.txt")
    text = (tmp_path / "cameras.txt").read_text().replace("SIMPLE_RADIAL", "FANCY_LENS")
    (tmp_path / "cameras.txt").write_text(text)
    with pytest.raises(ValueError, match=rf"{tmp_path}: pycolmap cannot read the reconstruction"):
        poses.load_reconstruction(tmp_path)


@pytest.mark.parametrize("name", ["../x.jpg", "a/../../x.jpg", "/abs.jpg", "C:\\photos\\x.jpg", ""])
def test_image_poses_refuse_names_outside_the_photo_folder(name):
    camera = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))
    with pytest.raises(ValueError, match="image"):
        poses.ImagePose(name, camera, IDENTITY_POSE)


def _random_similarity(seed=0):
    rotation = Rotation.random(random_state=seed).as_matrix()
    return similarity_matrix(3.7, rotation, np.array([120.0, -45.0, 8.0]))


def test_transformed_poses_project_transformed_points_to_the_same_pixels(lund):
    world_from_sfm = _random_similarity()
    moved = lund.transformed(world_from_sfm)
    points_world = moved.points_world
    expected = lund.points_sfm @ world_from_sfm[:3, :3].T + world_from_sfm[:3, 3]
    np.testing.assert_allclose(points_world, expected)
    for before, after in zip(lund.images, moved.images, strict=True):
        pixels_before = world_to_pixels(before.camera, before.cam_from_world, lund.points_sfm)
        pixels_after = world_to_pixels(after.camera, after.cam_from_world, points_world)
        np.testing.assert_allclose(pixels_after, pixels_before, rtol=1e-9, atol=1e-6)  # far off-image: rtol
        center_world = world_from_sfm[:3, :3] @ before.center_world + world_from_sfm[:3, 3]
        np.testing.assert_allclose(after.center_world, center_world, atol=1e-9)


def test_transformed_keeps_the_camera_frame_metric(lund):
    # A point 1 SfM unit in front of a camera is s metres in front of it after the transform.
    moved = lund.transformed(_random_similarity())
    before, after = lund.images[0], moved.images[0]
    point_sfm = before.cam_from_world[:, :3].T @ (np.array([0.0, 0.0, 1.0]) - before.cam_from_world[:, 3])
    point_world = moved.world_from_sfm[:3, :3] @ point_sfm + moved.world_from_sfm[:3, 3]
    np.testing.assert_allclose(after.cam_from_world[:, :3] @ point_world + after.cam_from_world[:, 3],
                               [0.0, 0.0, 3.7], atol=1e-9)


def test_transforming_twice_composes_and_refuses_non_similarities(lund):
    first, second = _random_similarity(1), _random_similarity(2)
    twice = lund.transformed(first).transformed(second)
    once = lund.transformed(second @ first)
    np.testing.assert_allclose(twice.world_from_sfm, second @ first, rtol=1e-12, atol=1e-9)
    for a, b in zip(twice.images, once.images, strict=True):
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-8)
    sheared = np.eye(4)
    sheared[0, 1] = 0.5
    with pytest.raises(ValueError, match="not a similarity"):
        lund.transformed(sheared)


def test_the_camera_table_round_trips_through_parquet(lund, tmp_path):
    table = poses.camera_table(lund.transformed(_random_similarity()))
    assert table.schema.equals(poses.CAMERA_TABLE_SCHEMA)
    assert table.num_rows == 29 and len(table["cam_from_world"][0]) == 12
    path = poses.write_camera_table(table, tmp_path / "cameras" / "table.parquet")
    assert sorted(p.name for p in path.parent.iterdir()) == ["table.parquet"]  # no temporary left
    read = poses.read_camera_table(path)
    assert read == lund.transformed(_random_similarity()).images


def test_reading_a_broken_camera_table_names_the_file_and_the_image(lund, tmp_path):
    table = poses.camera_table(lund)
    pq.write_table(table.drop_columns(["params"]), tmp_path / "no_params.parquet")
    with pytest.raises(ValueError, match=r"no_params\.parquet: camera table lacks column\(s\) \['params'\]"):
        poses.read_camera_table(tmp_path / "no_params.parquet")
    short = table.set_column(5, "cam_from_world", pa.array([[1.0, 2.0]] * 29, pa.list_(pa.float64())))
    pq.write_table(short, tmp_path / "short.parquet")
    with pytest.raises(ValueError, match=r"short\.parquet, row 0 \(image '01\.jpg'\): cam_from_world has 2"):
        poses.read_camera_table(tmp_path / "short.parquet")
    (tmp_path / "junk.parquet").write_text("not parquet")
    with pytest.raises(ValueError, match=r"junk\.parquet: cannot read camera table"):
        poses.read_camera_table(tmp_path / "junk.parquet")
