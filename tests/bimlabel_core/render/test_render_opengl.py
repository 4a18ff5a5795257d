"""The `opengl` backend (moderngl on a real EGL context) against the reference and the numba backend.

Skipped only when no EGL context can be created, and then failed instead when CI is set.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from bimlabel_core.bim.ifc_model import read_models
from bimlabel_core.cameras.camera_models import Camera, pixel_grid_rays
from bimlabel_core.render.base import Scene, camera_tables_for, file_priority, get_renderer
from bimlabel_core.render.gl_layout import render_layout
from bimlabel_core.synth.ifc_builder import ModelBuilder
from bimlabel_core.synth.trajectory import look_at
from tests.bimlabel_core.render.render_cases import (
    CAMERAS,
    WIDE_FISHEYE,
    agreement,
    check_camera_plane_case,
    site_poses,
    site_views,
)

SILHOUETTE_TOLERANCE = (0.01, 3)
"""Undistorted camera: |opengl - numba| <= 1% of the count + 3 px per element (GL's fill rule and float32
projection against the numba backend's exact edge test on pixel centres)."""


@pytest.fixture(scope="module")
def opengl():
    """The backend's module once an EGL context exists."""
    try:
        from bimlabel_core.render import gl_programs

        gl_programs.shared_context()
    except (ValueError, ImportError) as exc:
        if os.environ.get("CI"):
            pytest.fail(f"CI is set but the opengl backend cannot start: {exc}")
        pytest.skip(f"no OpenGL EGL context here: {exc}")
    from bimlabel_core.render import opengl as module

    return module


def views_with_wide_fisheye(model):
    """The 22 site views plus the wide fisheye at an outside and an inside pose."""
    poses = site_poses(model)
    return site_views(model) + [(WIDE_FISHEYE, poses[k]) for k in (7, 19)]


def test_opengl_agrees_with_reference_on_schependomlaan(opengl, schependomlaan_model):
    model = schependomlaan_model
    result = agreement(model, views_with_wide_fisheye(model), opengl.OpenGLRenderer(Scene.from_model(model)))
    assert result.worst_pixels >= 0.998 and result.worst_iou >= 0.99, result.by_model


def test_opengl_agrees_with_reference_on_tekla(opengl, tekla_model):
    model = tekla_model
    result = agreement(model, views_with_wide_fisheye(model), opengl.OpenGLRenderer(Scene.from_model(model)))
    assert result.worst_pixels >= 0.998 and result.worst_iou >= 0.99, result.by_model


def test_depth_is_the_camera_z_of_the_reference_where_the_element_agrees(opengl, tekla_model):
    scene = Scene.from_model(tekla_model)
    gl, reference = opengl.OpenGLRenderer(scene), get_renderer("reference", scene)
    for camera, pose in site_views(tekla_model)[1:3]:
        a, b = gl.render(camera, pose), reference.render(camera, pose)
        same = (a.element_index == b.element_index) & (b.element_index >= 0)
        close = np.abs(a.depth_m[same] - b.depth_m[same]) <= 1e-4 + 1e-4 * b.depth_m[same]
        assert close.mean() >= 0.998  # elsewhere another face of the same element, thinner than a texel
        np.testing.assert_allclose(a.depth_m[same], b.depth_m[same], rtol=0.05)
        assert np.isinf(a.depth_m[a.element_index < 0]).all()
        assert a.element_index.dtype == np.int32 and a.depth_m.dtype == np.float32
        assert a.element_index.shape == (camera.height, camera.width)


def coincident_walls(tmp_path):
    """Two walls modelled at the same place (as in federated models) and a column in front."""
    builder = ModelBuilder.new()
    builder.box("IfcWall", "first", (-3.0, 0.0, 0.0), (6.0, 0.2, 3.0))
    builder.box("IfcWall", "second", (-3.0, 0.0, 0.0), (6.0, 0.2, 3.0))
    builder.box("IfcColumn", "column", (-0.2, -2.0, 0.0), (0.4, 0.4, 3.0))
    return read_models([builder.write(tmp_path / "twice.ifc")])


@pytest.mark.parametrize("prefer", ["first", "second"])
def test_coincident_walls_go_to_the_lower_priority_as_in_the_reference(opengl, tmp_path, prefer):
    model = coincident_walls(tmp_path)
    names = model.column("name")
    priority = np.arange(model.num_elements, dtype=np.int32)
    priority[names.index(prefer)] = -1
    scene = Scene.from_model(model, priority=priority)
    gl, reference = opengl.OpenGLRenderer(scene), get_renderer("reference", scene)
    pose = look_at([1.0, -8.0, 1.6], [0.0, 0.0, 1.4])
    for camera in CAMERAS:
        a, b = gl.render(camera, pose), reference.render(camera, pose)
        assert (a.element_index == b.element_index).mean() >= 0.999, camera.model
        other = names.index("second" if prefer == "first" else "first")
        assert a.visible_px[names.index(prefer)] > 5_000 and other not in a.visible_px, camera.model


def plated_wall(tmp_path, copy_offset_m: float | None = None):
    """A wall 0.25 m thick with a 1 mm plate (as Tekla's PL1*250) and a 0.2 mm layer (a damp-proof course)
    on its face toward y < 0; with copy_offset_m, a copy of the wall in a second file moved that far
    along +y (away from the plate): a copy by depth_ties' box rule, not a coincident surface."""
    builder = ModelBuilder.new()
    builder.box("IfcWall", "wall", (-3.0, 0.0, 0.0), (6.0, 0.25, 3.0))
    builder.box("IfcPlate", "plate", (-1.55, -0.001, 0.62), (1.1, 0.001, 0.9))
    builder.box("IfcCovering", "layer", (0.45, -0.0002, 1.35), (1.05, 0.0002, 0.85))
    paths = [builder.write(tmp_path / "walls.ifc")]
    if copy_offset_m is not None:
        copy = ModelBuilder.new()
        copy.box("IfcWall", "wall copy", (-3.0, copy_offset_m, 0.0), (6.0, 0.25, 3.0))
        paths.append(copy.write(tmp_path / "copy.ifc"))
    return read_models(paths)


def views_of_the_plated_wall() -> dict[str, np.ndarray]:
    """cam_from_world by name: frontal, the plate and the layer near the image's edge, and oblique at 60
    and 75 degrees from the wall's normal (from either side); the plate and the layer lie wholly in
    the frame of every camera of CAMERAS."""
    target = np.array([0.0, 0.0, 1.5])

    def oblique(angle_deg: float, side: float) -> np.ndarray:
        a = np.radians(angle_deg)
        return look_at(target + 6.0 * np.array([side * np.sin(a), -np.cos(a), 0.0]) + [0.0, 0.0, 0.07], target)

    return {"frontal": look_at([0.13, -6.1, 1.47], [0.05, 0.0, 1.52]),
            "off centre": look_at([0.3, -5.3, 1.6], [-1.2, 0.0, 2.2]),
            "oblique 60": oblique(60.0, 1.0), "oblique 75": oblique(75.0, -1.0)}


def test_a_1mm_plate_and_a_0_2mm_layer_show_their_full_silhouette_on_a_wall_of_better_priority(opengl, tmp_path):
    model = plated_wall(tmp_path)
    names = model.column("name")
    priority = np.arange(model.num_elements, dtype=np.int32)
    priority[names.index("wall")] = -1  # the wall would win every tie: the plate and the layer are none
    scene = Scene.from_model(model, priority=priority)
    gl, reference = opengl.OpenGLRenderer(scene), get_renderer("reference", scene)
    thin = [names.index("plate"), names.index("layer")]
    for view, pose in views_of_the_plated_wall().items():
        for camera in CAMERAS:
            a, b = gl.render(camera, pose), reference.render(camera, pose)
            assert (a.element_index == b.element_index).mean() >= 0.999, (view, camera.model)
            full = gl.full_silhouette_px(camera, pose, thin)
            in_frame = gl.full_silhouette_px(camera, pose, thin, margin=0.0)
            for element in thin:
                assert full[element] == in_frame[element] > 100, (view, camera.model, names[element])
                assert a.visible_px.get(element, 0) == full[element], (view, camera.model, names[element])


@pytest.mark.parametrize("prefer", ["walls.ifc", "copy.ifc"])
def test_a_copy_04mm_off_goes_to_the_preferred_file_and_the_plate_stays_in_front(opengl, tmp_path, prefer):
    model = plated_wall(tmp_path, copy_offset_m=0.0004)
    names = model.column("name")
    wall, copy, plate = (names.index(name) for name in ("wall", "wall copy", "plate"))
    scene = Scene.from_model(model, priority=file_priority(model, prefer=(prefer,)))
    groups = scene.groups()
    assert groups[wall] == groups[copy] != groups[plate]
    preferred, other = (wall, copy) if prefer == "walls.ifc" else (copy, wall)
    gl, reference = opengl.OpenGLRenderer(scene), get_renderer("reference", scene)
    for view, pose in views_of_the_plated_wall().items():
        for camera in CAMERAS:
            a, b = gl.render(camera, pose), reference.render(camera, pose)
            assert (a.element_index == b.element_index).mean() >= 0.999, (view, camera.model)
            # the other file's wall shows only on the 0.4 mm rim that the preferred one does not cover
            assert a.visible_px[preferred] > 10_000, (view, camera.model)
            assert a.visible_px.get(other, 0) <= 0.001 * a.visible_px[preferred], (view, camera.model)
            assert a.visible_px[plate] == gl.full_silhouette_px(camera, pose, [plate])[plate], (view, camera.model)


def test_more_faces_than_pass_a_stores_exactly_is_a_value_error(opengl, tmp_path, monkeypatch):
    monkeypatch.setattr(opengl, "_MAX_EXACT_FLOAT", 8)
    with pytest.raises(ValueError, match="36 faces of 3 elements, at most 8 of each"):
        opengl.OpenGLRenderer(Scene.from_model(coincident_walls(tmp_path)))


def test_triangles_crossing_the_camera_plane_and_behind_it(opengl, tmp_path):
    check_camera_plane_case(tmp_path, opengl.OpenGLRenderer, CAMERAS + [WIDE_FISHEYE])


def test_a_column_behind_a_wall_is_hidden_and_its_silhouette_counts_what_shows(opengl, tmp_path):
    camera, pose = CAMERAS[0], look_at([0.0, -8.0, 1.5], [0.0, 0.0, 1.5])
    for wall_y, hidden in ((-2.0, True), (20.0, False)):
        builder = ModelBuilder.new()
        builder.box("IfcColumn", "column", (-0.2, -0.2, 0.0), (0.4, 0.4, 3.0))
        builder.box("IfcWall", "wall", (-3.0, wall_y, 0.0), (6.0, 0.2, 3.5))
        model = read_models([builder.write(tmp_path / f"scene{wall_y}.ifc")])
        column = model.column("name").index("column")
        renderer = opengl.OpenGLRenderer(Scene.from_model(model))
        shown = renderer.render(camera, pose).visible_px.get(column, 0)
        full = renderer.full_silhouette_px(camera, pose, [column])[column]
        assert (shown == 0) if hidden else (shown > 1000 and full == shown)


def test_full_silhouettes_match_the_numba_backend(opengl, tekla_model):
    scene = Scene.from_model(tekla_model)
    gl, numba = opengl.OpenGLRenderer(scene), get_renderer("numba", scene)
    for camera, pose in site_views(tekla_model)[:4]:  # undistorted (drawn with GL) and distorted cameras
        visible = sorted(numba.render(camera, pose).visible_px)
        a = gl.full_silhouette_px(camera, pose, visible + [10**6])
        b = numba.full_silhouette_px(camera, pose, visible + [10**6])
        assert a[10**6] == 0
        if camera.is_pinhole:
            relative, pixels = SILHOUETTE_TOLERANCE
            for element in visible:
                assert abs(a[element] - b[element]) <= relative * b[element] + pixels, element
        else:
            assert a == b


def test_small_tiles_give_the_same_buffers_and_counts(opengl, tmp_path):
    builder = ModelBuilder.new()
    for k in range(5):
        builder.box("IfcColumn", f"column{k}", (-4.0 + 2 * k, -0.2 * k, 0.0), (0.4, 0.4, 3.0))
    builder.box("IfcWall", "wall", (-6.0, 3.0, 0.0), (12.0, 0.2, 3.5))
    scene = Scene.from_model(read_models([builder.write(tmp_path / "row.ifc")]))
    whole, tiled = opengl.OpenGLRenderer(scene), opengl.OpenGLRenderer(scene, max_tile_px=200)
    pose = look_at([0.5, -9.0, 1.6], [0.0, 0.0, 1.4])
    for camera in CAMERAS[:2] + CAMERAS[3:4]:  # undistorted, OPENCV, fisheye
        assert len(tiled._render_layout(camera)[1].tiles) >= 4
        a, b = whole.render(camera, pose), tiled.render(camera, pose)
        assert (a.element_index == b.element_index).mean() >= 0.9995, camera.model
    camera = CAMERAS[0]  # undistorted: its 1440 x 1080 canvas is drawn in 200 x 200 tiles
    visible = sorted(whole.render(camera, pose).visible_px)
    a, b = whole.full_silhouette_px(camera, pose, visible), tiled.full_silhouette_px(camera, pose, visible)
    for element in visible:
        assert abs(a[element] - b[element]) <= 2, element


def test_a_large_image_is_cut_into_tiles_that_resolve_every_pixel_once():
    camera = Camera("OPENCV", 1368, 912, np.array([1000.0, 1000.0, 684.0, 456.0, -0.1, 0.02, 0, 0]))
    rays = pixel_grid_rays(camera, (0, 0), np.float32)
    layout = render_layout(rays, supersample=1.5, max_tile=512, guard=2)
    assert all(t.width <= 512 and t.height <= 512 for t in layout.tiles) and len(layout.tiles) >= 12
    pixels = np.concatenate(layout.pixels)
    assert len(pixels) == camera.width * camera.height and len(np.unique(pixels)) == len(pixels)


def test_each_camera_is_laid_out_once(opengl, tekla_model, monkeypatch):
    calls = []
    monkeypatch.setattr(opengl, "render_layout", lambda *a, **k: calls.append(1) or render_layout(*a, **k))
    renderer = opengl.OpenGLRenderer(Scene.from_model(tekla_model))
    views = site_views(tekla_model)
    for camera, pose in views[:3] + views[5:8]:  # three cameras, two photos each
        renderer.render(camera, pose)
    assert len(calls) == 3


def test_a_closed_renderer_leaves_the_others_drawing(opengl, tmp_path):
    scene = Scene.from_model(coincident_walls(tmp_path))
    pose = look_at([1.0, -8.0, 1.6], [0.0, 0.0, 1.4])
    first, second = opengl.OpenGLRenderer(scene), opengl.OpenGLRenderer(scene)
    before = second.render(CAMERAS[1], pose).element_index
    first.close()  # its programs and buffers are its own: the second renderer's stay
    np.testing.assert_array_equal(second.render(CAMERAS[1], pose).element_index, before)
    assert (before >= 0).mean() > 0.1


def test_opengl_renderers_share_the_ray_tables_of_their_distorted_full_silhouettes(opengl, tekla_model):
    tables = camera_tables_for("opengl")
    renderers = [get_renderer("opengl", Scene.from_model(tekla_model), tables) for _ in range(2)]
    camera, pose = next((c, p) for c, p in zip(CAMERAS, site_poses(tekla_model, 4, 2), strict=False)
                        if not c.is_pinhole)
    counts, kept = [], []
    for renderer in renderers:
        counts.append(renderer.full_silhouette_px(camera, pose, list(range(tekla_model.num_elements))))
        kept.append(len(tables))
    assert counts[0] == counts[1] and kept[1] == kept[0] > 0  # the second renderer built no tables of its own
    tables.clear()
    assert len(tables) == 0


def test_no_egl_context_is_a_one_line_value_error(opengl, monkeypatch):
    from bimlabel_core.render import gl_programs

    def no_display(**_):
        raise RuntimeError("eglInitialize failed\n(0x3001)")

    monkeypatch.setitem(gl_programs._STATE, "pid", None)
    monkeypatch.setitem(gl_programs._STATE, "ctx", None)
    monkeypatch.setattr(gl_programs.moderngl, "create_standalone_context", no_display)
    with pytest.raises(ValueError, match="backend 'opengl' has no OpenGL 4.3 EGL context: eglInitialize") as info:
        get_renderer("opengl", Scene(np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.int32),
                                     np.array([0], np.int32)))
    assert "\n" not in str(info.value)


def test_without_moderngl_the_backend_is_a_value_error():
    code = ("import sys; sys.modules['moderngl'] = None; import numpy as np; "
            "from bimlabel_core.render.base import Scene, get_renderer\n"
            "try:\n    get_renderer('opengl', Scene(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), "
            "np.zeros(0, np.int32)))\nexcept ValueError as exc:\n    print(exc)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "renderer backend 'opengl' needs a package that is missing" in out.stdout


def test_the_backend_is_imported_only_when_chosen():
    code = ("import sys, bimlabel_core.render.base; "
            "print('moderngl' in sys.modules, 'bimlabel_core.render.opengl' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
