"""Back-face removal of the numba renderer: which faces may go, and that nothing visible changes."""

import numpy as np

from bimlabel_core.bim.ifc_model import read_models
from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.render.base import Scene, get_renderer
from bimlabel_core.render.numba_zbuffer import closed_solids
from bimlabel_core.synth.ifc_builder import ModelBuilder
from bimlabel_core.synth.trajectory import look_at

CAMERA = Camera("OPENCV", 320, 240, np.array([260.0, 260.0, 160.0, 120.0, -0.2, 0.03, 0.0, 0.0]))


def _box_model(tmp_path):
    builder = ModelBuilder.new()
    builder.box("IfcColumn", "column", (0.0, 0.0, 0.0), (0.4, 0.4, 3.0))
    builder.box("IfcWall", "wall", (-3.0, 2.0, 0.0), (6.0, 0.2, 3.0))  # origin, size
    return read_models([builder.write(tmp_path / "boxes.ifc")])


def _signs(vertices, faces, face_element):
    cull, _ = closed_solids(np.asarray(vertices, float), np.asarray(faces, np.int64), np.asarray(face_element))
    return cull


def test_closed_boxes_are_solids_and_an_open_or_flipped_mesh_is_told_apart(tmp_path):
    model = _box_model(tmp_path)
    cull = _signs(model.vertices_m, model.faces, model.face_element)
    assert (cull != 0).all()  # both boxes closed, one orientation throughout each
    open_faces = model.faces[model.face_element == 0][1:]  # one triangle removed: not closed any more
    assert (_signs(model.vertices_m, open_faces, np.zeros(len(open_faces), np.int32)) == 0).all()
    faces = model.faces[model.face_element == 0]
    flipped = _signs(model.vertices_m, faces[:, ::-1], np.zeros(len(faces), np.int32))
    assert set(flipped) == {-int(cull[0])}  # inward-facing mesh: the other side is culled
    mixed = faces.copy()
    mixed[0] = mixed[0, ::-1]  # one face turned the wrong way: inconsistent, never culled
    assert (_signs(model.vertices_m, mixed, np.zeros(len(faces), np.int32)) == 0).all()


def test_dropping_back_faces_changes_no_pixel_outside_and_inside_a_solid(tmp_path):
    model = _box_model(tmp_path)
    scene = Scene.from_model(model)
    numba, reference = get_renderer("numba", scene), get_renderer("reference", scene)
    poses = [look_at([0.2, -6.0, 1.5], [0.2, 0.0, 1.5]),  # outside everything
             look_at([0.0, 2.1, 1.5], [0.0, 8.0, 1.5]),  # inside the wall: its inner faces are what it sees
             look_at([0.2, 0.2, 1.0], [0.2, 2.0, 1.0])]  # inside the column
    for pose in poses:
        a, b = numba.render(CAMERA, pose), reference.render(CAMERA, pose)
        assert (a.element_index == b.element_index).mean() >= 0.998
        elements = sorted(b.visible_px)
        assert elements
        full_a = numba.full_silhouette_px(CAMERA, pose, elements)
        full_b = reference.full_silhouette_px(CAMERA, pose, elements)
        for e in elements:
            assert abs(full_a[e] - full_b[e]) <= 0.002 * full_b[e] + 20
    wall = model.column("name").index("wall")
    assert numba.render(CAMERA, poses[1]).visible_px == {wall: CAMERA.width * CAMERA.height}  # its inner face
