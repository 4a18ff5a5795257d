"""The depth-tie rule (render.depth_ties): thin layers of distinct elements are seen by their exact depth,
only copies of one element in two files and coincident surfaces tie (numba and reference backends; the
opengl backend has the same cases in test_render_opengl)."""

import numpy as np
import pytest

from bimlabel_core.bim.ifc_model import read_models
from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.render.base import Scene, file_priority, get_renderer
from bimlabel_core.render.depth_ties import coordinate_noise_m, copy_groups, element_boxes
from bimlabel_core.synth.ifc_builder import ModelBuilder
from bimlabel_core.synth.trajectory import look_at
from tests.bimlabel_core.render.render_cases import CAMERAS, reference_index, site_views

BACKENDS = ["numba", "reference"]

VIEWS = {
    "frontal": look_at([0.5, -6.0, 1.4], [0.5, 0.0, 1.4]),
    "oblique 65 degrees": look_at([-6.0, -2.8, 1.4], [0.6, 0.0, 1.4]),
    "oblique 75 degrees from above": look_at([-7.0, -1.9, 3.5], [0.8, 0.0, 1.2]),
    "grazing 84 degrees": look_at([-9.0, -0.9, 1.4], [0.9, 0.0, 1.4]),
}


def layered_wall(folder, copy_offset_m: float | None = None):
    """A 250 mm wall (wall.ifc) with a 1 mm plate and a 0.2 mm layer on its face toward -y (layers.ifc);
    with copy_offset_m, a copy of the wall in copy.ifc, moved by that much away from the camera."""
    wall = ModelBuilder.new()
    wall.box("IfcWall", "wall", (-3.0, 0.0, 0.0), (6.0, 0.25, 3.0))
    layers = ModelBuilder.new()
    layers.box("IfcPlate", "plate 1 mm", (-1.0, -0.001, 0.5), (1.0, 0.001, 1.0))
    layers.box("IfcCovering", "layer 0.2 mm", (0.5, -0.0002, 1.2), (1.2, 0.0002, 0.8))
    paths = [wall.write(folder / "wall.ifc"), layers.write(folder / "layers.ifc")]
    if copy_offset_m is not None:
        copy = ModelBuilder.new()
        copy.box("IfcWall", "wall copy", (-3.0, copy_offset_m, 0.0), (6.0, 0.25, 3.0))
        paths.append(copy.write(folder / "copy.ifc"))
    return read_models(paths)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_1_mm_plate_and_a_0_2_mm_layer_on_a_wall_are_seen_whole(tmp_path, backend):
    model = layered_wall(tmp_path)
    names = model.column("name")
    plate, layer, wall = (names.index(n) for n in ("plate 1 mm", "layer 0.2 mm", "wall"))
    renderer = get_renderer(backend, Scene.from_model(model))
    for view, pose in VIEWS.items():
        for camera in CAMERAS:
            shown = renderer.render(camera, pose).visible_px
            full = renderer.full_silhouette_px(camera, pose, [plate, layer], margin=0.0)
            assert full[plate] > 50 and full[layer] > 20, (view, camera.model)
            # nothing stands in front of the layers: every pixel of their projection shows them
            assert shown.get(plate, 0) == full[plate], (view, camera.model, "plate")
            assert shown.get(layer, 0) == full[layer], (view, camera.model, "layer")
            assert shown[wall] > 10 * full[plate], (view, camera.model)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("prefer", ["wall.ifc", "copy.ifc"])
def test_a_copy_of_the_wall_in_another_file_goes_to_the_preferred_file_and_the_plate_stays_in_front(
        tmp_path, backend, prefer):
    model = layered_wall(tmp_path, copy_offset_m=0.0004)  # the copy's file wrote its faces 0.4 mm farther
    names = model.column("name")
    plate, wall, copy = (names.index(n) for n in ("plate 1 mm", "wall", "wall copy"))
    scene = Scene.from_model(model, priority=file_priority(model, (prefer,)))
    assert scene.groups()[wall] == scene.groups()[copy] != scene.groups()[plate]
    renderer = get_renderer(backend, scene)
    exact = get_renderer(backend, Scene.from_model(model, tie_tolerance_m=1e-12))
    winner, loser = (wall, copy) if prefer == "wall.ifc" else (copy, wall)
    for view, pose in VIEWS.items():
        for camera in CAMERAS[:3]:
            rendering = renderer.render(camera, pose)
            shown = rendering.visible_px
            full = renderer.full_silhouette_px(camera, pose, [plate], margin=0.0)
            assert shown[winner] > 5_000 and shown.get(loser, 0) <= 0.01 * shown[winner], (view, camera.model)
            # the loser shows only where it alone is hit: along the 0.4 mm it sticks out at the far edges
            at_loser = rendering.element_index == loser
            assert (exact.render(camera, pose).element_index[at_loser] == loser).all(), (view, camera.model)
            assert shown.get(plate, 0) == full[plate] > 50, (view, camera.model)


@pytest.mark.parametrize("backend", BACKENDS)
def test_numba_and_reference_agree_on_the_layered_wall(tmp_path, backend):
    model = layered_wall(tmp_path, copy_offset_m=0.0004)
    renderer = get_renderer(backend, Scene.from_model(model))
    for pose in VIEWS.values():
        for camera in CAMERAS:
            index = renderer.render(camera, pose).element_index
            truth = reference_index(model, camera, pose)
            assert (index == truth).mean() >= 0.9995, camera.model


def test_on_tekla_the_tie_rule_changes_nothing_that_exact_depth_order_shows(tekla_model):
    """Tekla's 1 mm plates on its walls: the default rule shows what the plain nearest surface shows,
    except where two elements' surfaces are flush (there the priority decides, not float rounding)."""
    exact = get_renderer("numba", Scene.from_model(tekla_model, tie_tolerance_m=1e-12))
    default = get_renderer("numba", Scene.from_model(tekla_model))
    plates = {e for e, name in enumerate(tekla_model.column("name")) if name.startswith("PL")}
    assert plates
    seen_plates = 0
    for camera, pose in site_views(tekla_model)[:8]:
        a, b = default.render(camera, pose), exact.render(camera, pose)
        differ = a.element_index != b.element_index
        assert differ.mean() <= 0.0005
        # a 1 mm layer lies >= 1 mm behind along any ray; flush surfaces within float32 rounding
        assert (np.abs(a.depth_m[differ] - b.depth_m[differ]) <= 2.5e-4).all()
        ids, counts = np.unique(b.element_index[b.element_index >= 0], return_counts=True)
        for element in ids[counts >= 1000]:
            x, y = a.element_index == element, b.element_index == element
            assert np.logical_and(x, y).sum() / np.logical_or(x, y).sum() >= 0.99
        seen_plates += len(plates & set(ids[counts >= 50].tolist()))
    assert seen_plates > 0


def test_copies_are_elements_of_two_files_whose_boxes_overlap_by_half():
    boxes = np.array([
        [0, 0, 0, 1, 1, 3],            # 0: a window in file 0
        [0, 0, 0, 1, 1, 2.7],          # 1: the same window in file 1, without its sill (IoU 0.9)
        [0, 0, 0, 1, 1, 1.2],          # 2: a smaller part in file 1 (IoU 0.4 with 0)
        [0, -0.001, 0, 1, 0, 3],       # 3: a 1 mm plate on 0's face, file 1
        [0, 0, 0, 1, 1, 3],            # 4: an identical element in file 0 (same file as 0: coincident, no copy)
        [np.nan] * 6,                  # 5: no faces
    ], float)
    groups = copy_groups(boxes, np.array([0, 1, 1, 1, 0, 0]), 0.001)
    assert groups.tolist() == [0, 0, 2, 3, 0, 5]  # 4 joins through its copy 1, not as 0's twin
    assert copy_groups(boxes[[0, 4]], np.array([0, 0]), 0.001).tolist() == [0, 1]


def test_coordinate_noise_follows_the_float32_step_of_the_largest_coordinate():
    assert coordinate_noise_m(np.array([[1.0, 2.0, 3.0]])) == pytest.approx(8 * 3.0 * 2.0**-24)
    assert coordinate_noise_m(np.array([[1000.0, 0.0, 0.0]])) == pytest.approx(4.77e-4, rel=1e-2)
    assert coordinate_noise_m(np.zeros((0, 3))) > 0


def test_element_boxes_are_the_bounds_of_each_elements_faces():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [5, 5, 5], [6, 5, 7], [5, 6, 5]], np.float32)
    boxes = element_boxes(vertices, np.array([[0, 1, 2], [3, 4, 5]]), np.array([0, 2]), 3)
    np.testing.assert_array_equal(boxes[0], [0, 0, 0, 1, 2, 0])
    np.testing.assert_array_equal(boxes[2], [5, 5, 5, 6, 6, 7])
    assert np.isnan(boxes[1]).all()


def _quads(depths_m, tilts, priority, copy_group):
    """Frontal 4 m squares at the given depths (z = depth + tilt * x) in front of a camera at the
    origin looking along +z, one element each."""
    vertices, faces = [], []
    for k, (z, tilt) in enumerate(zip(depths_m, tilts, strict=True)):
        corners = [(-2.0, -2.0), (2.0, -2.0), (2.0, 2.0), (-2.0, 2.0)]
        vertices += [(x, y, z + tilt * x) for x, y in corners]
        faces += [(4 * k, 4 * k + 1, 4 * k + 2), (4 * k, 4 * k + 2, 4 * k + 3)]
    n = len(depths_m)
    return Scene(np.array(vertices, np.float32), np.array(faces, np.int32), np.repeat(np.arange(n, dtype=np.int32), 2),
                 np.array(priority, np.int32), 0.001, np.array(copy_group, np.int32))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("tilt", [0.0005, -0.0005])  # which face is drawn first
def test_a_copy_behind_the_nearest_wins_and_a_distinct_element_behind_it_never_shows(backend, tilt):
    # A nearest (priority 1); B, a copy of A 0.9 mm behind (priority 0); D, distinct, 0.1 mm behind A
    scene = _quads([5.0, 5.0009, 5.0001], [0.0, tilt, 0.0], priority=[1, 0, 5], copy_group=[0, 0, 2])
    camera = Camera("PINHOLE", 64, 48, np.array([50.0, 50.0, 32.0, 24.0]))
    index = get_renderer(backend, scene).render(camera, np.eye(4)[:3]).element_index
    assert (index[23:25, 31:33] == 1).all()  # B, never D (B lies within 1 mm of A only near the centre)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("tilt", [0.0003, -0.0003])
def test_a_chain_of_copies_ties_only_within_the_window_of_the_nearest(backend, tilt):
    # copies at 0, 0.7 and 1.4 mm, priorities 2, 1, 0: the third lies beyond 1 mm of the nearest
    scene = _quads([5.0, 5.0007, 5.0014], [0.0, tilt, -tilt], priority=[2, 1, 0], copy_group=[0, 0, 0])
    camera = Camera("PINHOLE", 64, 48, np.array([50.0, 50.0, 32.0, 24.0]))
    index = get_renderer(backend, scene).render(camera, np.eye(4)[:3]).element_index
    assert (index[23:25, 31:33] == 1).all()
