"""Visibility rendering: every backend against the per-pixel ray-casting reference, and occlusion cases."""

import numpy as np
import pytest

from bimlabel_core.camera_models import Camera
from bimlabel_core.ifc_model import IngestSettings, read_models
from bimlabel_core.render.base import Scene, get_renderer
from bimlabel_core.synth.ifc_builder import ModelBuilder
from bimlabel_core.synth.trajectory import interior_views, look_at, orbit

W, H = 480, 360
FAST_BACKENDS = ["numba"]

CAMERAS = [
    Camera("PINHOLE", W, H, np.array([400.0, 410.0, 241.0, 179.0])),
    Camera("OPENCV", W, H, np.array([380.0, 380.0, 240.0, 180.0, -0.25, 0.04, 0.001, -0.0005])),
    Camera("FULL_OPENCV", W, H, np.array([390.0, 392.0, 238.0, 182.0, -0.2, 0.05, 0.0008, 0.0006,
                                          -0.01, 0.01, 0.002, 0.001])),
    Camera("OPENCV_FISHEYE", W, H, np.array([220.0, 220.0, 240.0, 180.0, 0.05, -0.01, 0.002, -0.0004])),
    Camera("SIMPLE_RADIAL", W, H, np.array([420.0, 240.0, 180.0, -0.08])),
]


def site_poses(model, n_outside: int = 14, n_inside: int = 8) -> list[np.ndarray]:
    (x0, y0, z0), (x1, y1, z1) = model.bbox_m()
    center = np.array([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2])
    radius = 0.9 * max(x1 - x0, y1 - y0)
    outside = orbit(center, radius, [z0 + 1.6, z1 + 4.0], per_ring=n_outside // 2)
    inside = interior_views([(center[0], center[1]), (x0 + 0.3 * (x1 - x0), y0 + 0.4 * (y1 - y0))],
                            per_point=n_inside // 2, height_m=z0 + 1.6)
    return outside + inside


def agreement(model, poses, backend):
    scene = Scene.from_model(model)
    fast, reference = get_renderer(backend, scene), get_renderer("reference", scene)
    worst_pixels, worst_iou = 1.0, 1.0
    for k, pose in enumerate(poses):
        camera = CAMERAS[k % len(CAMERAS)]
        a, b = fast.render(camera, pose), reference.render(camera, pose)
        assert (b.element_index >= 0).mean() > 0.02, f"camera {k} sees almost nothing"
        worst_pixels = min(worst_pixels, float((a.element_index == b.element_index).mean()))
        for element, count in b.visible_px.items():
            if count >= 1000:
                inter = np.logical_and(a.element_index == element, b.element_index == element).sum()
                union = np.logical_or(a.element_index == element, b.element_index == element).sum()
                worst_iou = min(worst_iou, inter / union)
    return worst_pixels, worst_iou


@pytest.fixture(scope="module")
def tekla_model(shared_data):
    return read_models([shared_data / "ifc" / "samples" / "tekla_mini_project.ifc"], IngestSettings())


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_backend_agrees_with_reference_on_schependomlaan(schependomlaan_model, backend):
    pixels, iou = agreement(schependomlaan_model, site_poses(schependomlaan_model), backend)
    assert pixels >= 0.998 and iou >= 0.99


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_backend_agrees_with_reference_on_tekla(tekla_model, backend):
    pixels, iou = agreement(tekla_model, site_poses(tekla_model), backend)
    assert pixels >= 0.998 and iou >= 0.99


def column_and_wall(tmp_path, wall_y: float):
    builder = ModelBuilder.new()
    builder.box("IfcColumn", "column", (-0.2, -0.2, 0.0), (0.4, 0.4, 3.0))
    builder.box("IfcWall", "wall", (-3.0, wall_y, 0.0), (6.0, 0.2, 3.5))
    model = read_models([builder.write(tmp_path / f"scene{wall_y}.ifc")])
    return model, model.column("name").index("column")


@pytest.mark.parametrize("backend", FAST_BACKENDS + ["reference"])
def test_a_column_behind_a_wall_is_invisible_until_the_wall_moves(tmp_path, backend):
    camera, pose = CAMERAS[1], look_at([0.0, -8.0, 1.5], [0.0, 0.0, 1.5])
    model, column = column_and_wall(tmp_path, wall_y=-2.0)
    hidden = get_renderer(backend, Scene.from_model(model)).render(camera, pose)
    assert hidden.visible_px.get(column, 0) == 0
    model, column = column_and_wall(tmp_path, wall_y=20.0)  # behind the column now
    renderer = get_renderer(backend, Scene.from_model(model))
    shown = renderer.render(camera, pose)
    assert shown.visible_px[column] > 1000
    full = renderer.full_silhouette_px(camera, pose, [column])[column]
    assert full == shown.visible_px[column]


@pytest.mark.parametrize("backend", FAST_BACKENDS + ["reference"])
def test_an_element_half_out_of_the_frame_is_half_visible(tmp_path, backend):
    builder = ModelBuilder.new()
    builder.box("IfcWall", "wall", (0.0, 0.0, 0.0), (4.0, 0.2, 2.0))
    model = read_models([builder.write(tmp_path / "wall.ifc")])
    camera = CAMERAS[0]
    fx, cx = camera.params[0], camera.params[2]
    # a camera 10 m in front whose left image border (u = 0) looks at the wall's middle (x = 2 m)
    eye_x = 2.0 + cx / fx * 10.0
    pose = look_at([eye_x, -10.0, 1.0], [eye_x, 0.0, 1.0])
    renderer = get_renderer(backend, Scene.from_model(model))
    visible = renderer.render(camera, pose).visible_px[0]
    full = renderer.full_silhouette_px(camera, pose, [0])[0]
    assert visible / full == pytest.approx(0.5, abs=0.01)


def test_triangles_crossing_the_camera_plane_and_behind_it(tmp_path):
    builder = ModelBuilder.new()
    builder.box("IfcSlab", "floor", (-20.0, -20.0, -0.3), (40.0, 40.0, 0.3))  # under and behind the camera
    builder.box("IfcWall", "behind", (-5.0, -6.0, 0.0), (10.0, 0.2, 3.0))
    model = read_models([builder.write(tmp_path / "floor.ifc")])
    pose = look_at([0.0, 0.0, 1.5], [0.0, 10.0, 1.0])
    scene = Scene.from_model(model)
    for camera in CAMERAS:
        a = get_renderer("numba", scene).render(camera, pose)
        b = get_renderer("reference", scene).render(camera, pose)
        assert (a.element_index == b.element_index).mean() >= 0.998, camera.model
        assert model.column("name").index("behind") not in a.visible_px
        assert a.visible_px[model.column("name").index("floor")] > 0.2 * W * H


def test_unknown_backend_and_spherical_camera_are_refused(tmp_path):
    builder = ModelBuilder.new()
    builder.box("IfcColumn", "c", (0.0, 0.0, 0.0), (0.4, 0.4, 3.0))
    scene = Scene.from_model(read_models([builder.write(tmp_path / "c.ifc")]))
    with pytest.raises(ValueError, match="'vulkan' is not known"):
        get_renderer("vulkan", scene)
    spherical = Camera("EQUIRECTANGULAR", 64, 32, np.array([64.0, 32.0]))
    with pytest.raises(ValueError, match="EQUIRECTANGULAR"):
        get_renderer("numba", scene).render(spherical, look_at([5, 5, 1], [0, 0, 1]))
