"""The numba backend's per-camera ray tables: state of a renderer (or of renderers that share them), never
of the process."""

import numpy as np

from bimlabel_core.bim.ifc_model import read_models
from bimlabel_core.render.base import Scene
from bimlabel_core.render.numba_zbuffer import CameraTables, NumbaRenderer
from bimlabel_core.synth.ifc_builder import ModelBuilder
from bimlabel_core.synth.trajectory import look_at
from tests.bimlabel_core.render.render_cases import CAMERAS

POSE = look_at([0.0, -8.0, 1.5], [0.0, 0.0, 1.5])


def _scene(tmp_path, name: str, wall_y: float) -> Scene:
    builder = ModelBuilder.new()
    builder.box("IfcColumn", "column", (-0.2, -0.2, 0.0), (0.4, 0.4, 3.0))
    builder.box("IfcWall", "wall", (-3.0, wall_y, 0.0), (6.0, 0.2, 3.5))
    return Scene.from_model(read_models([builder.write(tmp_path / f"{name}.ifc")]))


def test_each_renderer_keeps_its_own_camera_tables(tmp_path):
    scene = _scene(tmp_path, "scene", 2.0)
    first, second = NumbaRenderer(scene), NumbaRenderer(scene)
    first.render(CAMERAS[1], POSE)
    assert len(first.camera_tables) == 1 and len(second.camera_tables) == 0
    for _ in range(2):  # a camera's first full silhouette may be counted on a window of the canvas, not kept
        first.full_silhouette_px(CAMERAS[1], POSE, [0, 1])
    assert len(first.camera_tables) == 2  # the image, and the image with a full-silhouette margin


def test_renderers_given_one_camera_tables_build_a_cameras_tables_once(tmp_path):
    shared = CameraTables()
    near = NumbaRenderer(_scene(tmp_path, "near", 2.0), shared)
    far = NumbaRenderer(_scene(tmp_path, "far", 6.0), shared)
    for camera in CAMERAS[:2]:
        near.render(camera, POSE)
        far.render(camera, POSE)
    assert len(shared) == 2 and near.camera_tables is far.camera_tables is shared


def test_cleared_camera_tables_are_built_again_and_render_the_same(tmp_path):
    renderer = NumbaRenderer(_scene(tmp_path, "scene", 2.0))
    for camera in CAMERAS[:2]:  # an undistorted camera and a distorted one
        before = renderer.render(camera, POSE)
        full = renderer.full_silhouette_px(camera, POSE, sorted(before.visible_px))
        index, depth = before.element_index.copy(), before.depth_m.copy()
        renderer.camera_tables.clear()
        assert len(renderer.camera_tables) == 0
        again = renderer.render(camera, POSE)
        np.testing.assert_array_equal(again.element_index, index)
        np.testing.assert_array_equal(again.depth_m, depth)
        assert renderer.full_silhouette_px(camera, POSE, sorted(before.visible_px)) == full
