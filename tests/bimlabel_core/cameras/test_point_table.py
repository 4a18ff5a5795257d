"""Tests of bimlabel_core.cameras.point_table: the observation's points in the BIM frame and which photo
observes which, as the reconstruction's tracks say."""

import numpy as np
import pycolmap
import pytest

from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.cameras.point_table import (
    read_point_table,
    read_point_views,
    write_point_table,
    write_point_views,
)
from bimlabel_core.cameras.poses import load_reconstruction
from bimlabel_core.synth.demo_site import write_reconstruction

CAMERA = Camera("PINHOLE", 100, 80, np.array([90.0, 90.0, 50.0, 40.0]))


def _model(folder):
    """Three photos, four points: point k seen by the photos in VIEWS[k]."""
    poses = [np.hstack([np.eye(3), [[-float(k)], [0.0], [0.0]]]) for k in range(3)]
    xyz = np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [2.0, 0.5, 6.0], [0.5, -0.5, 4.0]])
    views = [[0, 1], [0, 1, 2], [2], [1, 2]]
    seen = [[(k, np.array([50.0, 40.0])) for k in photos] for photos in views]
    return write_reconstruction(folder, CAMERA, ["a.jpg", "b.jpg", "c.jpg"], poses, (xyz, seen)), xyz, views


def test_the_points_move_into_the_bim_frame_with_their_tracks(tmp_path):
    model, xyz, views = _model(tmp_path / "model")
    world_from_sfm = np.array([[0, -2.0, 0, 10], [2.0, 0, 0, 20], [0, 0, 2.0, 30], [0, 0, 0, 1]])
    poses = load_reconstruction(model).transformed(world_from_sfm)
    write_point_table(poses, tmp_path / "points.parquet")
    write_point_views(poses, tmp_path / "point_views.parquet")
    cloud = read_point_table(tmp_path / "points.parquet")
    assert np.allclose(cloud.xyz_m, xyz @ world_from_sfm[:3, :3].T + world_from_sfm[:3, 3])
    assert cloud.track_length.tolist() == [len(v) for v in views]
    assert cloud.reliable(2, 2.0).tolist() == [True, True, False, True]
    seen = read_point_views(tmp_path / "point_views.parquet", {"a.jpg", "c.jpg"})
    assert sorted(seen) == ["a.jpg", "c.jpg"]
    assert seen["a.jpg"].tolist() == [0, 1] and seen["c.jpg"].tolist() == [1, 2, 3]
    assert read_point_views(tmp_path / "missing.parquet", {"a.jpg"}) == {}  # an older cache: no tracks


def test_an_unknown_point_error_passes_and_a_large_one_does_not(tmp_path):
    from bimlabel_core.cameras.point_table import PointCloud

    cloud = PointCloud(np.zeros((3, 3)), np.array([np.nan, 1.0, 5.0], np.float32), np.array([3, 3, 3], np.int32))
    assert cloud.reliable(3, 2.0).tolist() == [True, True, False]


def test_a_file_that_is_not_a_point_table_is_named(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    pq.write_table(pa.table({"x": [1.0]}), tmp_path / "points.parquet")
    with pytest.raises(ValueError, match=r"points\.parquet: not a point table"):
        read_point_table(tmp_path / "points.parquet")


def test_renamed_photos_keep_their_tracks(tmp_path):
    from bimlabel_core.cameras.photo_names import renamed

    model, _, _ = _model(tmp_path / "model")
    poses = renamed(load_reconstruction(model), {"a.jpg": "site/A.JPG"})
    assert sorted(poses.point_views) == ["b.jpg", "c.jpg", "site/A.JPG"]
    assert pycolmap.Reconstruction(str(model)).num_points3D() == 4
