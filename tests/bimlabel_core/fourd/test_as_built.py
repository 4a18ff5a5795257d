"""Tests of bimlabel_core.fourd.as_built and fourd.detection: the as_built.csv reader and scan-vs-BIM detection."""

import numpy as np
import pytest

from bimlabel_core.bim.ifc_model import read_models
from bimlabel_core.cameras.camera_models import Camera
from bimlabel_core.cameras.poses import ImagePose
from bimlabel_core.fourd.as_built import read_as_built_csv
from bimlabel_core.fourd.detection import (
    DetectionSettings,
    detect_as_built,
    render_depth_maps,
    surface_samples,
    write_as_built_csv,
)
from bimlabel_core.synth.ifc_builder import ModelBuilder, frame_building


@pytest.fixture(scope="module")
def frame_model(tmp_path_factory):
    builder = ModelBuilder.new()
    frame_building(builder)
    return read_models([builder.write(tmp_path_factory.mktemp("frame") / "frame.ifc")])


def _cloud_of(model, present: np.ndarray, spacing_m: float = 0.04, noise_m: float = 0.01, seed: int = 1):
    """Points on the surfaces of the present elements, with Gaussian noise [m]."""
    keep = present[model.face_element]
    points, _, _ = surface_samples(model.vertices_m, model.faces[keep], model.face_element[keep], spacing_m,
                                   seed)
    return points + np.random.default_rng(seed).normal(0.0, noise_m, points.shape)


def _detect(model, points, **kwargs):
    return detect_as_built(model.vertices_m, model.faces, model.face_element, model.num_elements, points,
                           global_ids=model.column("global_id"), **kwargs)


def test_a_cloud_of_80_percent_of_the_elements_is_detected_with_precision_and_recall_of_95(frame_model):
    present = np.random.default_rng(7).random(frame_model.num_elements) < 0.8
    result = _detect(frame_model, _cloud_of(frame_model, present))
    detected = np.array([s == "detected" for s in result.status])
    true_positive = np.sum(detected & present)
    assert true_positive / detected.sum() >= 0.95
    assert true_positive / present.sum() >= 0.95
    assert not detected[~present].any()
    assert np.all(result.score[present] > 0.9) and np.all(result.samples > 0)
    assert {result.status[i] for i in np.flatnonzero(~present)} <= {"built", "not_built"}


def test_the_same_inputs_give_the_same_result(frame_model):
    points = _cloud_of(frame_model, np.ones(frame_model.num_elements, bool), spacing_m=0.1)
    a, b = _detect(frame_model, points), _detect(frame_model, points)
    assert a.status == b.status
    np.testing.assert_array_equal(a.score, b.score)


def test_surface_samples_follow_the_area_and_reach_every_element(frame_model):
    model = frame_model
    points, normals, owner = surface_samples(model.vertices_m, model.faces, model.face_element, spacing_m=0.1)
    tri = frame_model.vertices_m.astype(float)[frame_model.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()
    assert abs(len(points) - area / 0.01) < 0.01 * area / 0.01
    assert set(owner.tolist()) == set(range(frame_model.num_elements))
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)


def _look_at(center, target, name: str) -> ImagePose:
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    rotation = np.stack([x, np.cross(z, x), z])  # camera frame: x right, y down, z forward
    return ImagePose(name, Camera("PINHOLE", 320, 240, np.array([250.0, 250.0, 160.0, 120.0])),
                     np.c_[rotation, -rotation @ center])


@pytest.fixture(scope="module")
def wall_scene(tmp_path_factory):
    """A wall, a column hidden behind it (absent from the cloud), a floor; three cameras in front."""
    builder = ModelBuilder.new()
    builder.box("IfcWall", "Front wall", (0, 0, 0), (6, 0.3, 3))
    builder.box("IfcColumn", "Hidden column", (2.8, 2, 0), (0.4, 0.4, 2.5))
    builder.box("IfcSlab", "Floor", (-5, -10, -0.3), (16, 20, 0.3))
    model = read_models([builder.write(tmp_path_factory.mktemp("wall") / "wall.ifc")])
    poses = [_look_at(np.array([3.0 + dx, -8.0, 1.6]), [3.0, 1.0, 1.0], f"img{i}.jpg")
             for i, dx in enumerate((-2.0, 0.0, 2.0))]
    names = model.column("name")
    present = np.array([n != "Hidden column" for n in names])
    return model, poses, _cloud_of(model, present, noise_m=0.005), names.index("Hidden column")


def test_an_element_hidden_behind_a_wall_stays_built_rather_than_not_built(wall_scene):
    model, poses, points, hidden = wall_scene
    settings = DetectionSettings(min_observed_fraction=0.2)
    depth = render_depth_maps(model.vertices_m, model.faces, model.face_element, poses)
    occluded = _detect(model, points, poses=poses, depth_maps=depth, settings=settings)
    assert occluded.observed[hidden] == 0 and occluded.status[hidden] == "built"
    assert np.isnan(occluded.score[hidden])
    assert [s for i, s in enumerate(occluded.status) if i != hidden] == ["detected", "detected"]
    # without the depth maps nothing hides the column's front face: it looks absent
    see_through = _detect(model, points, poses=poses, settings=settings)
    assert see_through.observed[hidden] > 0 and see_through.status[hidden] == "not_built"


def test_a_sample_seen_by_one_camera_only_is_not_observed(wall_scene):
    model, poses, points, _ = wall_scene
    result = _detect(model, points, poses=poses[:1])
    assert result.observed.sum() == 0 and set(result.status) == {"built"}


def test_points_seen_by_fewer_than_min_views_cameras_are_dropped(wall_scene):
    model, _, points, _ = wall_scene
    result = _detect(model, points, point_views=np.ones(len(points), int))
    assert result.matched.sum() == 0 and "detected" not in result.status


def test_a_depth_map_of_the_wrong_size_is_refused(wall_scene):
    model, poses, points, _ = wall_scene
    with pytest.raises(ValueError, match=r"img0.jpg.*depth map is \(10, 10\)"):
        _detect(model, points, poses=poses, depth_maps={"img0.jpg": np.ones((10, 10))})


def test_the_written_csv_reads_back_as_the_contract_table(frame_model, tmp_path):
    present = np.arange(frame_model.num_elements) % 4 != 0
    result = _detect(frame_model, _cloud_of(frame_model, present, spacing_m=0.05))
    path = write_as_built_csv(result, tmp_path / "out" / "as_built.csv")
    assert read_as_built_csv(path) == result.as_mapping()
    header = path.read_text().splitlines()[0]
    assert header == "GlobalId,status,score,samples,observed,matched"
    assert [p.name for p in path.parent.iterdir()] == ["as_built.csv"]  # no temporary file left


@pytest.mark.parametrize(("text", "message"), [
    ("GlobalId,status\nA,detected\nB,maybe\n", r"as_built.csv:3: status 'maybe' of B"),
    ("GlobalId,state\nA,detected\n", r"as_built.csv:1: missing column\(s\) status"),
    ("GlobalId,status\nA,detected\nA,not_built\n", r"as_built.csv:3: A is not_built here but detected"),
])
def test_a_bad_as_built_csv_names_file_and_line(tmp_path, text, message):
    path = tmp_path / "as_built.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_as_built_csv(path)


def test_the_as_built_csv_reads_statuses_and_ignores_other_columns(tmp_path):
    path = tmp_path / "as_built.csv"
    path.write_text("GlobalId,status,score\nA,detected,0.9\nB,Built,\nC,not_built,0\n")
    assert read_as_built_csv(path) == {"A": "detected", "B": "built", "C": "not_built"}
