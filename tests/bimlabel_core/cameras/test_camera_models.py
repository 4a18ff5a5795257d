"""Tests of bimlabel_core.cameras.camera_models against pycolmap 4.2 (the reference implementation)."""

import numpy as np
import pycolmap
import pytest

from bimlabel_core.cameras.camera_models import (
    MODEL_NAMES,
    NUM_PARAMS,
    PARAM_NAMES,
    Camera,
    cam_from_img,
    cam_ray_from_img,
    img_from_cam,
    pixel_grid_rays,
    unsupported_for_rendering,
    world_to_pixels,
)

WIDTH, HEIGHT = 1600, 1200
# Realistic distortion per model (focal lengths in pixels: 1200, or 800 for the fisheye models).
EXTRA_PARAMS = {
    "SIMPLE_PINHOLE": [],
    "PINHOLE": [],
    "SIMPLE_RADIAL": [-0.08],
    "RADIAL": [-0.1, 0.02],
    "OPENCV": [-0.25, 0.08, 0.0008, -0.0004],
    "OPENCV_FISHEYE": [0.05, -0.01, 0.002, -0.0005],
    "FULL_OPENCV": [-0.2, 0.05, 0.0005, -0.0003, 0.01, 0.05, 0.005, 0.001],
    "FOV": [0.9],
    "SIMPLE_RADIAL_FISHEYE": [0.02],
    "RADIAL_FISHEYE": [0.02, 0.005],
    "THIN_PRISM_FISHEYE": [0.05, -0.01, 0.0005, -0.0003, 0.001, -0.0002, 0.0004, -0.0002],
    "RAD_TAN_THIN_PRISM_FISHEYE": [0.02, -0.005, 0.001, 0.0, 0.0, 0.0, 0.0003, -0.0002,
                                   0.0005, -0.0001, 0.0002, 0.0001],
    "SIMPLE_DIVISION": [-0.1],
    "DIVISION": [-0.15],
    "SIMPLE_FISHEYE": [],
    "FISHEYE": [],
    "EUCM": [0.6, 1.05],
}
FISHEYE = {"OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "THIN_PRISM_FISHEYE",
           "RAD_TAN_THIN_PRISM_FISHEYE", "SIMPLE_FISHEYE", "FISHEYE"}


def make_camera(model: str, width: int = WIDTH, height: int = HEIGHT) -> Camera:
    """A camera of ``model`` with realistic, slightly asymmetric intrinsics and EXTRA_PARAMS distortion."""
    if model == "EQUIRECTANGULAR":
        return Camera(model, width, height, np.array([width, height], dtype=float))
    f = 800.0 if model in FISHEYE else 1200.0
    cx, cy = width / 2 + 3.2, height / 2 - 2.3
    intrinsics = [f, cx, cy] if PARAM_NAMES[model][0] == "f" else [f, 0.995 * f, cx, cy]
    return Camera(model, width, height, np.array(intrinsics + EXTRA_PARAMS[model]))


# Every model in its realistic configuration, plus OPENCV with a strong k1 and nothing else.
CAMERAS = {name: make_camera(name) for name in MODEL_NAMES}
CAMERAS["OPENCV_K1_ONLY"] = Camera("OPENCV", WIDTH, HEIGHT, np.array([2000.0, 2000.0, 800.0, 600.0,
                                                                      -0.25, 0.0, 0.0, 0.0]))


def pixels_inside(camera: Camera, n: int = 5000, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform([0, 0], [camera.width, camera.height], size=(n, 2))


@pytest.mark.parametrize("key", list(CAMERAS))
def test_img_from_cam_matches_pycolmap_for_points_in_the_field_of_view(key):
    camera = CAMERAS[key]
    reference = camera.to_pycolmap()
    rays = reference.cam_ray_from_img(pixels_inside(camera))
    assert np.all(np.isfinite(rays))
    points = rays * np.random.default_rng(1).uniform(0.5, 50.0, size=(len(rays), 1))
    expected = reference.img_from_cam(points)
    np.testing.assert_allclose(img_from_cam(camera, points), expected, rtol=0, atol=1e-6)


@pytest.mark.parametrize("key", list(CAMERAS))
def test_img_from_cam_matches_pycolmap_in_every_direction_including_behind(key):
    camera = CAMERAS[key]
    directions = np.random.default_rng(2).normal(size=(5000, 3))
    directions[:50, 2] = 0.0
    ours, theirs = img_from_cam(camera, directions), camera.to_pycolmap().img_from_cam(directions)
    np.testing.assert_array_equal(np.isnan(ours), np.isnan(theirs))
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-6)  # far-off pixels: relative


@pytest.mark.parametrize("key", list(CAMERAS))
def test_cam_ray_from_img_round_trips_through_img_from_cam(key):
    camera = CAMERAS[key]
    pixels = pixels_inside(camera)
    if key == "OPENCV_K1_ONLY":  # keep to the radius where r (1 - 0.25 r^2) is still invertible
        pixels = pixels[np.hypot(*((pixels - [800, 600]) / 2000).T) < 0.75]
    rays = cam_ray_from_img(camera, pixels)
    assert np.all(np.isfinite(rays))
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(img_from_cam(camera, rays), pixels, rtol=0, atol=1e-6)
    np.testing.assert_allclose(rays, camera.to_pycolmap().cam_ray_from_img(pixels), rtol=0, atol=1e-9)


@pytest.mark.parametrize("key", list(CAMERAS))
def test_cam_from_img_matches_pycolmap_inside_the_image(key):
    camera = CAMERAS[key]
    pixels = pixels_inside(camera)
    ours, theirs = cam_from_img(camera, pixels), camera.to_pycolmap().cam_from_img(pixels)
    if key == "OPENCV_K1_ONLY":  # pycolmap's unconverged corners are NaN for us; compare the rest
        theirs[np.isnan(ours).any(axis=1)] = np.nan
    np.testing.assert_array_equal(np.isnan(ours), np.isnan(theirs))
    np.testing.assert_allclose(ours, theirs, rtol=1e-9, atol=1e-6)


def test_pixels_beyond_the_distortion_fold_have_no_ray():
    camera = CAMERAS["OPENCV_K1_ONLY"]  # r (1 - 0.25 r^2) peaks at r_d = 0.7698 (r = 1.1547)
    radius_d = np.array([0.5, 0.76, 0.78, 0.9])
    pixels = np.stack([800.0 + 2000.0 * radius_d, np.full(4, 600.0)], axis=1)
    rays = cam_ray_from_img(camera, pixels)
    np.testing.assert_array_equal(np.isnan(rays).any(axis=1), [False, False, True, True])
    assert np.isnan(cam_from_img(camera, pixels)[2:]).all()
    small = Camera("OPENCV", 160, 120, np.array([100.0, 100.0, 80.0, 60.0, -0.25, 0.0, 0.0, 0.0]))
    grid = pixel_grid_rays(small, dtype=np.float64)  # corners at r_d = 1: beyond the fold
    radius_d = np.hypot(*np.meshgrid((np.arange(160) + 0.5 - 80) / 100, (np.arange(120) + 0.5 - 60) / 100))
    np.testing.assert_array_equal(np.isnan(grid[..., 0]), radius_d > 0.7698)


def test_fov_with_tiny_omega_inverts_colmaps_forward_model():
    # For omega^2 < 1e-4 COLMAP's FOV forward uses a Taylor factor (1 - omega^2/12 + omega^2 r^2/3) that is
    # not the inverse of its undistortion; we project exactly as pycolmap and invert that projection.
    camera = Camera("FOV", 640, 480, np.array([500.0, 500.0, 320.0, 240.0, 0.005]))
    pixels = pixels_inside(camera, 1000)
    rays = cam_ray_from_img(camera, pixels)
    np.testing.assert_allclose(img_from_cam(camera, rays), pixels, rtol=0, atol=1e-6)
    np.testing.assert_allclose(camera.to_pycolmap().img_from_cam(rays), pixels, rtol=0, atol=1e-6)


def test_wide_fisheye_rays_beyond_90_degrees_point_backwards():
    camera = Camera("FISHEYE", 1000, 1000, np.array([300.0, 300.0, 500.0, 500.0]))  # 1 rad per 300 px
    pixels = np.array([[500.0 + 300.0 * 2.0, 500.0], [500.0, 500.0 - 300.0 * 1.0]])
    rays = cam_ray_from_img(camera, pixels)
    np.testing.assert_allclose(rays, [[np.sin(2.0), 0.0, np.cos(2.0)], [0.0, -np.sin(1.0), np.cos(1.0)]],
                               atol=1e-12)
    normalised = cam_from_img(camera, pixels)
    assert np.isnan(normalised[0]).all()
    np.testing.assert_allclose(normalised[1], [0.0, -np.tan(1.0)], atol=1e-12)


def test_equirectangular_rays_cover_the_whole_sphere():
    camera = CAMERAS["EQUIRECTANGULAR"]
    pixels = np.array([[800.0, 600.0], [0.5, 600.0], [1200.0, 600.0], [800.0, 0.5]])
    rays = cam_ray_from_img(camera, pixels)
    np.testing.assert_allclose(rays[:3], [[0, 0, 1], [0, 0, -1], [1, 0, 0]], atol=1e-2)
    assert rays[3, 1] < -0.999  # the top row looks up (-y)
    assert np.isnan(cam_from_img(camera, pixels)[1]).all()


def test_points_behind_the_camera_are_nan_except_for_the_models_that_see_them():
    behind = np.array([[0.1, 0.2, -1.0], [0.0, 0.0, 0.0]])
    assert np.isnan(img_from_cam(CAMERAS["OPENCV"], behind)).all()
    assert np.isnan(img_from_cam(CAMERAS["FISHEYE"], behind)).all()
    assert np.isfinite(img_from_cam(CAMERAS["EQUIRECTANGULAR"], behind[:1])).all()


def test_world_to_pixels_applies_cam_from_world_then_img_from_cam():
    camera = CAMERAS["OPENCV"]
    angle = 0.3
    rotation = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    cam_from_world = np.hstack([rotation, [[0.5], [-0.2], [4.0]]])
    points_world = np.random.default_rng(3).uniform(-1, 1, size=(100, 3))
    expected = img_from_cam(camera, points_world @ rotation.T + cam_from_world[:, 3])
    np.testing.assert_allclose(world_to_pixels(camera, cam_from_world, points_world), expected, atol=1e-12)
    homogeneous = np.vstack([cam_from_world, [0, 0, 0, 1]])
    np.testing.assert_allclose(world_to_pixels(camera, homogeneous, points_world), expected, atol=1e-12)
    with pytest.raises(ValueError, match="cam_from_world"):
        world_to_pixels(camera, rotation, points_world)


def test_world_to_pixels_reproduces_the_lund_observations(shared_data):
    reconstruction = pycolmap.Reconstruction(str(shared_data / "sfm" / "lund" / "sparse" / "0"))
    (colmap_camera,) = reconstruction.cameras.values()
    camera = Camera.from_pycolmap(colmap_camera)
    assert (camera.model, camera.width, camera.height) == ("SIMPLE_RADIAL", 1024, 768)
    errors = []
    for image in reconstruction.images.values():
        observed = [p for p in image.points2D if p.has_point3D()]
        xyz = np.array([reconstruction.points3D[p.point3D_id].xyz for p in observed])
        projected = world_to_pixels(camera, image.cam_from_world().matrix(), xyz)
        errors.append(np.linalg.norm(projected - np.array([p.xy for p in observed]), axis=1))
    errors = np.concatenate(errors)
    assert errors.size > 1000 and np.all(np.isfinite(errors))
    assert errors.mean() < 1.0


@pytest.mark.parametrize("model", MODEL_NAMES)
def test_camera_round_trips_through_pycolmap(model):
    camera = CAMERAS[model]
    colmap_camera = camera.to_pycolmap()
    assert colmap_camera.model.name == model
    assert (colmap_camera.width, colmap_camera.height) == (camera.width, camera.height)
    np.testing.assert_array_equal(colmap_camera.params, camera.params)
    assert Camera.from_pycolmap(colmap_camera) == camera
    assert len(camera.params) == NUM_PARAMS[model] == len(colmap_camera.params)


@pytest.mark.parametrize("model", [m for m in MODEL_NAMES if m != "EQUIRECTANGULAR"])
def test_calibration_matrix_matches_pycolmap(model):
    camera = CAMERAS[model]
    np.testing.assert_array_equal(camera.calibration_matrix(), camera.to_pycolmap().calibration_matrix())


def test_equirectangular_has_no_calibration_matrix_and_cannot_be_rendered():
    camera = CAMERAS["EQUIRECTANGULAR"]
    with pytest.raises(ValueError, match="EQUIRECTANGULAR"):
        camera.calibration_matrix()
    assert "spherical" in unsupported_for_rendering(camera)
    assert all(unsupported_for_rendering(CAMERAS[m]) is None for m in MODEL_NAMES if m != "EQUIRECTANGULAR")


def test_a_wrong_param_count_raises_naming_the_model():
    with pytest.raises(ValueError, match=r"OPENCV camera needs 8 params \(fx, fy, cx, cy, k1, k2, p1, p2\)"):
        Camera("OPENCV", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))


def test_an_unknown_model_raises_listing_the_supported_ones():
    message = r"camera model 'BROWN' is not supported \(supported: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL"
    with pytest.raises(ValueError, match=message):
        Camera("BROWN", 640, 480, np.array([500.0, 320.0, 240.0]))


@pytest.mark.parametrize(("params", "problem"), [([500.0, np.nan, 240.0], "non-finite"),
                                                 ([0.0, 320.0, 240.0], "f must be > 0")])
def test_bad_params_raise_naming_the_problem(params, problem):
    with pytest.raises(ValueError, match=f"SIMPLE_PINHOLE camera.*{problem}"):
        Camera("SIMPLE_PINHOLE", 640, 480, np.array(params))


def test_bad_sizes_and_shapes_raise():
    with pytest.raises(ValueError, match="width must be a positive integer"):
        Camera("SIMPLE_PINHOLE", 0, 480, np.array([500.0, 320.0, 240.0]))
    with pytest.raises(ValueError, match=r"points_cam must have shape \(n, 3\)"):
        img_from_cam(CAMERAS["PINHOLE"], np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"pixels must have shape \(n, 2\)"):
        cam_from_img(CAMERAS["PINHOLE"], np.zeros(2))


def test_camera_params_are_a_read_only_copy():
    params = np.array([500.0, 320.0, 240.0])
    camera = Camera("SIMPLE_PINHOLE", 640, 480, params)
    params[0] = 1.0
    assert camera.params[0] == 500.0
    with pytest.raises(ValueError):
        camera.params[0] = 2.0


def test_is_pinhole_means_no_distortion():
    assert CAMERAS["SIMPLE_PINHOLE"].is_pinhole and CAMERAS["PINHOLE"].is_pinhole
    assert Camera("OPENCV", 640, 480, np.array([500.0, 500.0, 320, 240, 0, 0, 0, 0])).is_pinhole
    assert Camera("EUCM", 640, 480, np.array([500.0, 500.0, 320, 240, 0.0, 1.0])).is_pinhole
    assert not CAMERAS["OPENCV"].is_pinhole
    assert not CAMERAS["EUCM"].is_pinhole
    assert not Camera("OPENCV_FISHEYE", 640, 480, np.array([500.0, 500.0, 320, 240, 0, 0, 0, 0])).is_pinhole
    assert not CAMERAS["EQUIRECTANGULAR"].is_pinhole


@pytest.mark.parametrize("key", ["OPENCV", "FULL_OPENCV", "OPENCV_K1_ONLY", "OPENCV_FISHEYE", "DIVISION",
                                 "EQUIRECTANGULAR"])
def test_pixel_grid_rays_element_rc_is_cam_from_img_of_that_pixel_centre(key):
    camera = CAMERAS[key]
    mx, my = 40, 25
    grid = pixel_grid_rays(camera, (mx, my), dtype=np.float64)
    assert grid.shape == (camera.height + 2 * my, camera.width + 2 * mx, 2) and grid.dtype == np.float64
    rng = np.random.default_rng(4)
    r = np.concatenate([rng.integers(0, grid.shape[0], 500), [0, 0, grid.shape[0] - 1]])
    c = np.concatenate([rng.integers(0, grid.shape[1], 500), [0, grid.shape[1] - 1, 0]])
    expected = cam_from_img(camera, np.stack([c - mx + 0.5, r - my + 0.5], axis=1))
    np.testing.assert_allclose(grid[r, c], expected, rtol=0, atol=1e-12)


def test_pixel_grid_rays_of_a_pinhole_is_the_closed_form_and_float32_by_default():
    camera = CAMERAS["PINHOLE"]
    fx, fy, cx, cy = camera.params
    grid = pixel_grid_rays(camera, (3, 2))
    assert grid.shape == (HEIGHT + 4, WIDTH + 6, 2) and grid.dtype == np.float32
    cols, rows = np.arange(WIDTH + 6) - 3 + 0.5, np.arange(HEIGHT + 4) - 2 + 0.5
    np.testing.assert_allclose(grid[..., 0], np.broadcast_to((cols - cx) / fx, (HEIGHT + 4, WIDTH + 6)),
                               rtol=1e-6)
    np.testing.assert_allclose(grid[..., 1], np.broadcast_to(((rows - cy) / fy)[:, None], grid.shape[:2]),
                               rtol=1e-6)


def test_pixel_grid_rays_rejects_negative_margins_and_non_float_dtypes():
    with pytest.raises(ValueError, match="margin_px"):
        pixel_grid_rays(CAMERAS["PINHOLE"], (-1, 0))
    with pytest.raises(ValueError, match="dtype must be float32 or float64"):
        pixel_grid_rays(CAMERAS["PINHOLE"], dtype=np.float16)
