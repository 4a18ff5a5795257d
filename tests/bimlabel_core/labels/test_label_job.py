"""Tests of bimlabel_core.labels.label_job: a batch's cache key holds its photos' poses and lenses."""

import numpy as np
import pytest

from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.cameras.poses import ImagePose, camera_table, write_camera_table
from bimlabel_core.labels.label_job import LabelJob, camera_rows_by_name

CAMERA = Camera("SIMPLE_RADIAL", 160, 120, np.array([110.0, 80.0, 60.0, 0.01]))


def _table(path, shift_m: float = 0.0):
    poses = [ImagePose(f"p{k}.jpg", CAMERA, np.hstack([np.eye(3), [[k + shift_m * (k == 1)], [0.0], [5.0]]]))
             for k in range(3)]
    return write_camera_table(camera_table(poses), path)


def _job(tmp_path, cameras, names=("p0.jpg", "p1.jpg"), rows=None) -> LabelJob:
    states = tmp_path / "states.parquet"
    states.write_bytes(b"states")
    rows = tuple(camera_rows_by_name(cameras).values()) if rows is None else rows
    return LabelJob(model_folder=str(tmp_path / "bim-1"), states_path=str(states), cameras_path=str(cameras),
                    image_names=names, images_dir=str(tmp_path), observation_date="2026-04-15", site="s",
                    categories=("wall",), camera_rows=rows)


def test_the_rows_are_plain_values_in_the_tables_order(tmp_path):
    rows = camera_rows_by_name(_table(tmp_path / "c.parquet"))
    assert list(rows) == ["p0.jpg", "p1.jpg", "p2.jpg"]
    name, model, width, height, params, cam_from_world = rows["p2.jpg"]
    assert (name, model, width, height, params) == ("p2.jpg", "SIMPLE_RADIAL", 160, 120, (110.0, 80.0, 60.0, 0.01))
    assert cam_from_world[0] == (1.0, 0.0, 0.0, 2.0) and len(cam_from_world) == 3


def test_a_moved_pose_of_a_photo_of_the_batch_changes_its_key_and_one_of_another_batch_does_not(tmp_path):
    key = _job(tmp_path, _table(tmp_path / "a.parquet")).cache_key()
    moved = _table(tmp_path / "b.parquet", shift_m=0.001)  # p1 moved by 1 mm
    assert _job(tmp_path, moved).cache_key() != key
    assert _job(tmp_path, moved, names=("p0.jpg",)).cache_key() == _job(
        tmp_path, _table(tmp_path / "a.parquet"), names=("p0.jpg",)).cache_key()
    copy = tmp_path / "copy.parquet"
    copy.write_bytes((tmp_path / "a.parquet").read_bytes())
    assert _job(tmp_path, copy).cache_key() == key  # a key of contents, not of paths


def test_a_job_without_the_row_of_one_of_its_photos_has_no_key(tmp_path):
    cameras = _table(tmp_path / "a.parquet")
    rows = camera_rows_by_name(cameras)
    with pytest.raises(ValueError, match=r"a\.parquet: the batch's job has no camera row for p1\.jpg"):
        _job(tmp_path, cameras, rows=(rows["p0.jpg"],)).cache_key()


def _points(folder, shift_m: float = 0.0):
    """A point table and its views file in folder (as the observation writes them)."""
    from bimlabel_core.cameras.point_table import (
        POINT_TABLE_FILE,
        POINT_VIEWS_FILE,
        write_point_table,
        write_point_views,
    )
    from bimlabel_core.cameras.poses import pose_set_from_images

    folder.mkdir(exist_ok=True)
    poses = pose_set_from_images([("p0.jpg", CAMERA, np.hstack([np.eye(3), [[0.0], [0.0], [5.0]]]))],
                                 points_sfm=[[0.0, 0.0, 1.0 + shift_m]])
    write_point_table(poses, folder / POINT_TABLE_FILE)
    write_point_views(poses, folder / POINT_VIEWS_FILE)
    return folder / POINT_TABLE_FILE


def test_the_key_of_a_job_without_occlusion_is_what_it_was_before_the_setting(tmp_path):
    import dataclasses

    cameras = _table(tmp_path / "a.parquet")
    job = _job(tmp_path, cameras)
    points = _points(tmp_path / "obs")
    assert dataclasses.replace(job, points_path=str(points)).cache_key() == job.cache_key()
    with_points = dataclasses.replace(job, occlusion="points", points_path=str(points))
    assert with_points.cache_key() != job.cache_key()
    moved = dataclasses.replace(with_points, points_path=str(_points(tmp_path / "moved", shift_m=0.01)))
    assert moved.cache_key() != with_points.cache_key()  # a changed point labels the batch again


def test_a_moved_neighbour_of_a_multiview_job_changes_its_key(tmp_path):
    import dataclasses

    def job(table):
        rows = tuple(camera_rows_by_name(table).values())
        return dataclasses.replace(_job(tmp_path, table, names=("p0.jpg",), rows=rows), occlusion="multiview",
                                   neighbours=(("p0.jpg", ("p1.jpg",)),))

    key = job(_table(tmp_path / "a.parquet")).cache_key()
    assert job(_table(tmp_path / "b.parquet", shift_m=0.001)).cache_key() != key  # p1, the neighbour, moved
    assert job(_table(tmp_path / "a.parquet")).neighbour_names() == ["p1.jpg"]
