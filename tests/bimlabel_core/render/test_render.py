"""Visibility rendering: every backend against the per-pixel ray-casting reference, and occlusion cases."""

import numpy as np
import pytest

from bimlabel_core.bim.ifc_model import read_models
from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.render.base import Scene, get_renderer
from bimlabel_core.synth.ifc_builder import ModelBuilder
from bimlabel_core.synth.trajectory import look_at
from tests.bimlabel_core.render.render_cases import CAMERAS, agreement, check_camera_plane_case, site_views

FAST_BACKENDS = ["numba"]


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_backend_agrees_with_reference_on_schependomlaan(schependomlaan_model, backend):
    model = schependomlaan_model
    result = agreement(model, site_views(model), get_renderer(backend, Scene.from_model(model)))
    assert result.worst_pixels >= 0.998 and result.worst_iou >= 0.99


@pytest.mark.parametrize("backend", FAST_BACKENDS)
def test_backend_agrees_with_reference_on_tekla(tekla_model, backend):
    result = agreement(tekla_model, site_views(tekla_model), get_renderer(backend, Scene.from_model(tekla_model)))
    assert result.worst_pixels >= 0.998 and result.worst_iou >= 0.99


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
    check_camera_plane_case(tmp_path, lambda scene: get_renderer("numba", scene), CAMERAS)


def test_unknown_backend_and_spherical_camera_are_refused(tmp_path):
    builder = ModelBuilder.new()
    builder.box("IfcColumn", "c", (0.0, 0.0, 0.0), (0.4, 0.4, 3.0))
    scene = Scene.from_model(read_models([builder.write(tmp_path / "c.ifc")]))
    with pytest.raises(ValueError, match="'vulkan' is not known"):
        get_renderer("vulkan", scene)
    spherical = Camera("EQUIRECTANGULAR", 64, 32, np.array([64.0, 32.0]))
    with pytest.raises(ValueError, match="EQUIRECTANGULAR"):
        get_renderer("numba", scene).render(spherical, look_at([5, 5, 1], [0, 0, 1]))
