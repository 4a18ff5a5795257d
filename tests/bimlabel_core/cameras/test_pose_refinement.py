"""Tests of bimlabel_core.cameras.pose_refinement: a registration a few centimetres off is refined
against the BIM surface, bounded, and kept where the refinement does not help."""

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.cameras.pose_refinement import refine_registration
from bimlabel_core.cameras.poses import pose_set_from_images
from bimlabel_core.geometry.similarity import decompose_similarity, transform_points

CAMERA = Camera("PINHOLE", 100, 80, np.array([90.0, 90.0, 50.0, 40.0]))
CENTRE = np.array([5.0, 4.0, 1.5])


def _building() -> trimesh.Trimesh:
    """Four walls, a slab and two columns, metres."""
    parts = [((10, 0.25, 3), (5, 0, 1.5)), ((10, 0.25, 3), (5, 8, 1.5)), ((0.25, 8, 3), (0, 4, 1.5)),
             ((0.25, 8, 3), (10, 4, 1.5)), ((10, 8, 0.3), (5, 4, -0.15)), ((0.4, 0.4, 3), (3, 3, 1.5)),
             ((0.4, 0.4, 3), (7, 5, 1.5))]
    boxes = [trimesh.creation.box(extents=e, transform=trimesh.transformations.translation_matrix(c))
             for e, c in parts]
    return trimesh.util.concatenate(boxes)


def _error(shift_m: float, turn_deg: float) -> np.ndarray:
    """A rigid error of the registration: a turn about the building's centre, then a shift."""
    axis = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    rotation = Rotation.from_rotvec(np.radians(turn_deg) * axis).as_matrix()
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = CENTRE - rotation @ CENTRE + shift_m * np.array([0.6, -0.6, 0.5]) / np.linalg.norm([0.6, -0.6, 0.5])
    return matrix


def _poses(points: np.ndarray, error: np.ndarray):
    """A pose set whose points (and one camera) sit where the erroneous registration puts them."""
    poses = pose_set_from_images([("a.jpg", CAMERA, np.hstack([np.eye(3), [[-5.0], [-4.0], [-20.0]]]))],
                                 points_sfm=points, point_views=np.full(len(points), 4))
    return poses.transformed(error)


def _surface_points(mesh: trimesh.Trimesh, count: int = 4000) -> np.ndarray:
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=1)
    return np.asarray(points)


def _residual(refined) -> tuple[float, float]:
    """(turn in degrees, shift at the centre in metres) left of the error after the refinement (the points'
    frame is the true one: the whole registration should be the identity)."""
    left = refined.world_from_sfm
    _, rotation, _ = decompose_similarity(left)
    turn = float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))))
    return turn, float(np.linalg.norm(transform_points(left, CENTRE[None])[0] - CENTRE))


def test_a_registration_5_cm_and_0_3_degrees_off_is_refined_onto_the_surface():
    mesh = _building()
    error = _error(0.05, 0.3)
    ground = np.column_stack([np.random.default_rng(2).uniform(-15, 25, (3000, 2)), np.full(3000, -1.0)])
    poses = _poses(np.vstack([_surface_points(mesh), ground]), error)  # the ground is not in the model
    refined, report = refine_registration(poses, mesh.vertices, mesh.faces)
    assert report["applied"], report["reason"]
    turn, shift = _residual(refined)
    assert turn < 0.02 and shift < 0.005
    assert report["median_distance_m"]["after"] < 0.2 * report["median_distance_m"]["before"]
    assert abs(report["turn_deg"] - 0.3) < 0.02 and report["scale"] == 1.0
    camera_before, camera_after = poses.images[0], refined.images[0]
    assert not np.allclose(camera_before.cam_from_world, camera_after.cam_from_world)  # every pose moves


def test_a_registration_already_on_the_surface_is_kept():
    mesh = _building()
    poses = _poses(_surface_points(mesh), np.eye(4))
    refined, report = refine_registration(poses, mesh.vertices, mesh.faces)
    assert refined is poses and not report["applied"]
    assert "no closer" in report["reason"]


def test_a_registration_far_off_is_not_refined_into_another_fit():
    mesh = _building()
    poses = _poses(_surface_points(mesh), _error(1.0, 5.0))  # not a registration error of a few cm
    refined, report = refine_registration(poses, mesh.vertices, mesh.faces)
    assert refined is poses and not report["applied"]
    assert "too large" in report["reason"] or "fewer than" in report["reason"]


def test_too_few_reliable_points_leave_the_registration_as_it_is():
    mesh = _building()
    poses = _poses(_surface_points(mesh, 30), _error(0.05, 0.3))
    refined, report = refine_registration(poses, mesh.vertices, mesh.faces)
    assert refined is poses and report == {"method": "icp", "applied": False, "points": 30,
                                           "reason": "30 reliable points, fewer than 50"}


@pytest.mark.parametrize("views", [2])
def test_points_seen_by_two_photos_only_do_not_count(views):
    mesh = _building()
    points = _surface_points(mesh, 400)
    poses = pose_set_from_images([("a.jpg", CAMERA, np.hstack([np.eye(3), [[0.0], [0.0], [-20.0]]]))],
                                 points_sfm=points, point_views=np.full(len(points), views))
    _, report = refine_registration(poses, mesh.vertices, mesh.faces)
    assert report["points"] == 0 and not report["applied"]
