"""Tests of bimlabel_core.cameras.registration: Umeyama, RANSAC, GCP files, specs, IfcMapConversion, ICP."""

import math

import ifcopenshell
import ifcopenshell.api.context
import ifcopenshell.api.georeference
import ifcopenshell.api.project
import ifcopenshell.api.root
import ifcopenshell.api.unit
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from bimlabel_core.cameras import registration as reg
from bimlabel_core.config.site import RegistrationSpec
from bimlabel_core.geometry import similarity


def _rotation_error_deg(rotation_a: np.ndarray, rotation_b: np.ndarray) -> float:
    cos = (np.trace(rotation_a @ rotation_b.T) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, cos))))


def _known_similarity(seed: int = 1) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    scale = 2.5
    rotation = Rotation.random(random_state=seed).as_matrix()
    translation = np.array([104.0, -97.0, 101.5])
    return scale, rotation, translation, similarity.similarity_matrix(scale, rotation, translation)


def _write_gcp(path, rows, header="name,x_sfm,y_sfm,z_sfm,x_world,y_world,z_world"):
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


def test_umeyama_recovers_an_exact_similarity():
    scale, rotation, translation, world_from_sfm = _known_similarity()
    points_sfm = np.random.default_rng(0).uniform(-10, 10, (8, 3))
    estimate = reg.similarity_from_points(points_sfm, similarity.transform_points(world_from_sfm, points_sfm))
    np.testing.assert_allclose(estimate, world_from_sfm, atol=1e-9)


def test_rigid_fit_keeps_unit_scale():
    _, rotation, translation, _ = _known_similarity()
    points_sfm = np.random.default_rng(0).uniform(-10, 10, (5, 3))
    rigid = similarity.similarity_matrix(1.0, rotation, translation)
    points_world = similarity.transform_points(rigid, points_sfm)
    estimate = reg.similarity_from_points(points_sfm, points_world, with_scale=False)
    np.testing.assert_allclose(estimate, rigid, atol=1e-9)


def test_ransac_recovers_a_known_similarity_from_noisy_points_and_flags_the_outlier():
    scale, rotation, translation, world_from_sfm = _known_similarity()
    rng = np.random.default_rng(42)
    points_sfm = rng.uniform(-12.0, 12.0, (7, 3))
    truth_world = similarity.transform_points(world_from_sfm, points_sfm)
    points_world = truth_world + rng.normal(0.0, 0.01, truth_world.shape)
    points_world[3] += np.array([3.0, -4.0, 0.0])  # a 5 m gross error
    names = [f"p{i}" for i in range(7)]

    result = reg.similarity_ransac(points_sfm, points_world, threshold_m=0.1, names=names)

    assert result.method == "gcp"
    assert result.names == tuple(names)
    np.testing.assert_array_equal(result.inliers, [True, True, True, False, True, True, True])
    assert abs(result.scale / scale - 1.0) < 1e-3
    got_scale, got_rotation, got_translation = similarity.decompose_similarity(result.world_from_sfm)
    assert _rotation_error_deg(got_rotation, rotation) < 0.05
    np.testing.assert_allclose(got_translation, translation, atol=0.02)
    mapped = similarity.transform_points(result.world_from_sfm, points_sfm)
    assert np.linalg.norm(mapped - truth_world, axis=1).max() < 0.02
    assert result.residuals_m[3] == pytest.approx(5.0, abs=0.1)
    assert result.rms_m < 0.03


def test_ransac_is_deterministic_for_a_seed():
    _, _, _, world_from_sfm = _known_similarity()
    rng = np.random.default_rng(3)
    points_sfm = rng.uniform(-5, 5, (40, 3))
    points_world = similarity.transform_points(world_from_sfm, points_sfm) + rng.normal(0, 0.02, (40, 3))
    points_world[:8] += 2.0
    first = reg.similarity_ransac(points_sfm, points_world, iterations=50, seed=7)
    second = reg.similarity_ransac(points_sfm, points_world, iterations=50, seed=7)
    np.testing.assert_array_equal(first.world_from_sfm, second.world_from_sfm)
    assert not first.inliers[:8].any()


def test_fewer_than_three_points_raise():
    points = np.array([[0.0, 0, 0], [1, 0, 0]])
    with pytest.raises(ValueError, match="at least 3"):
        reg.similarity_from_points(points, points)
    with pytest.raises(ValueError, match="at least 3"):
        reg.similarity_ransac(points, points)


def test_collinear_points_raise():
    points = np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3.0000001]])
    with pytest.raises(ValueError, match="collinear"):
        reg.similarity_from_points(points, points * 2.0)
    with pytest.raises(ValueError, match="3 of 4"):
        reg.similarity_ransac(points, points * 2.0)


def test_reading_control_points(tmp_path):
    path = _write_gcp(tmp_path / "gcp.csv", ["a,1,2,3,10,20,30", "b,4,5,6,40,50,60"])
    names, points_sfm, points_world = reg.read_gcp_csv(path)
    assert names == ("a", "b")
    np.testing.assert_array_equal(points_sfm, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(points_world, [[10, 20, 30], [40, 50, 60]])


def test_a_missing_gcp_column_names_the_file_and_the_column(tmp_path):
    header = "name,x_sfm,y_sfm,z_sfm,x_world,y_world"
    path = _write_gcp(tmp_path / "gcp.csv", ["a,1,2,3,10,20"], header=header)
    with pytest.raises(ValueError, match=r"gcp\.csv, line 1: missing column.*z_world"):
        reg.read_gcp_csv(path)


def test_a_gcp_value_that_is_not_a_number_names_the_file_and_the_line(tmp_path):
    path = _write_gcp(tmp_path / "gcp.csv", ["a,1,2,3,10,20,30", "b,4,five,6,40,50,60"])
    with pytest.raises(ValueError, match=r"gcp\.csv, line 3: y_sfm = 'five' is not a number"):
        reg.read_gcp_csv(path)


def test_duplicate_and_missing_gcp_files_raise(tmp_path):
    path = _write_gcp(tmp_path / "gcp.csv", ["a,1,2,3,10,20,30", "a,4,5,6,40,50,60"])
    with pytest.raises(ValueError, match="line 3: duplicate name 'a'"):
        reg.read_gcp_csv(path)
    with pytest.raises(ValueError, match="nope.csv: control point file does not exist"):
        reg.read_gcp_csv(tmp_path / "nope.csv")


def test_identity_spec_gives_the_identity():
    result = reg.registration_from_spec(RegistrationSpec("identity"))
    np.testing.assert_array_equal(result.world_from_sfm, np.eye(4))
    assert result.scale == 1.0 and result.method == "identity" and math.isnan(result.rms_m)


def _matrix_spec(matrix: np.ndarray) -> RegistrationSpec:
    return RegistrationSpec("matrix", world_from_sfm=tuple(tuple(row) for row in matrix.tolist()))


def test_matrix_spec_accepts_a_similarity_and_refuses_a_shear():
    _, _, _, world_from_sfm = _known_similarity()
    result = reg.registration_from_spec(_matrix_spec(world_from_sfm.round(9)))
    np.testing.assert_allclose(result.world_from_sfm, world_from_sfm, atol=1e-8)
    assert result.scale == pytest.approx(2.5)
    sheared = np.eye(4)
    sheared[0, 1] = 0.1
    with pytest.raises(ValueError, match="registration world_from_sfm: not a similarity"):
        reg.registration_from_spec(_matrix_spec(sheared))
    bad_row = np.eye(4)
    bad_row[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        reg.registration_from_spec(_matrix_spec(bad_row))


def test_gcp_spec_fits_the_points_of_its_file(tmp_path):
    _, _, _, world_from_sfm = _known_similarity()
    points_sfm = np.random.default_rng(5).uniform(-5, 5, (5, 3))
    points_world = similarity.transform_points(world_from_sfm, points_sfm)
    table = np.hstack([points_sfm, points_world])
    rows = [f"g{i}," + ",".join(f"{v:.12f}" for v in row) for i, row in enumerate(table)]
    _write_gcp(tmp_path / "gcp.csv", rows)
    result = reg.registration_from_spec(RegistrationSpec("gcp", gcp=str(tmp_path / "gcp.csv")))
    np.testing.assert_allclose(result.world_from_sfm, world_from_sfm, atol=1e-8)
    assert result.names == ("g0", "g1", "g2", "g3", "g4") and result.inliers.all()


def test_a_missing_control_point_file_is_named():
    with pytest.raises(ValueError, match="nope.csv: control point file does not exist"):
        reg.registration_from_spec(RegistrationSpec("gcp", gcp="/nowhere/nope.csv"))


def _georeferenced_model(length_prefix=None, scale=None, map_prefix=None, with_map_unit=True):
    """An IFC4 project with a 3D context, a length unit, an IfcProjectedCRS and an IfcMapConversion."""
    model = ifcopenshell.api.project.create_file(version="IFC4")
    ifcopenshell.api.root.create_entity(model, ifc_class="IfcProject", name="site")
    length = ifcopenshell.api.unit.add_si_unit(model, unit_type="LENGTHUNIT", prefix=length_prefix)
    ifcopenshell.api.unit.assign_unit(model, units=[length])
    ifcopenshell.api.context.add_context(model, context_type="Model")
    ifcopenshell.api.georeference.add_georeferencing(model)
    crs = {"Name": "EPSG:25832"}
    if with_map_unit:
        crs["MapUnit"] = ifcopenshell.api.unit.add_si_unit(model, unit_type="LENGTHUNIT", prefix=map_prefix)
    operation = {
        "Eastings": 500000.0,
        "Northings": 6000000.0,
        "OrthogonalHeight": 12.0,
        "XAxisAbscissa": 0.8,  # theta = atan2(0.6, 0.8): cos 0.8, sin 0.6
        "XAxisOrdinate": 0.6,
    }
    if scale is not None:
        operation["Scale"] = scale
    ifcopenshell.api.georeference.edit_georeferencing(
        model, projected_crs=crs, coordinate_operation=operation
    )
    return model


# The IFC point (1, 2, 3) m: E = 500000 + 0.8*1 - 0.6*2 = 499999.6, N = 6000000 + 0.6*1 + 0.8*2 = 6000002.2,
# H = 12 + 3 = 15 (map in metres).
EXPECTED_MAP_M = np.array([[499999.6, 6000002.2, 15.0]])


@pytest.mark.parametrize(
    "units",
    [
        {"length_prefix": None},
        {"length_prefix": None, "scale": 1.0},
        {"length_prefix": "MILLI", "scale": 0.001},
        {"length_prefix": "MILLI"},  # Scale omitted: derived from the units
    ],
)
def test_map_conversion_maps_an_ifc_point_to_hand_computed_map_coordinates(units):
    map_from_ifc_m = reg.map_from_ifc(_georeferenced_model(**units))
    mapped = similarity.transform_points(map_from_ifc_m, np.array([[1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(mapped, EXPECTED_MAP_M, rtol=0, atol=1e-9)


def test_map_conversion_with_a_kilometre_map_and_no_map_unit():
    model = _georeferenced_model(length_prefix="MILLI", scale=1e-6, map_prefix="KILO")
    model.by_type("IfcMapConversion")[0].Eastings = 500.0
    model.by_type("IfcMapConversion")[0].Northings = 6000.0
    model.by_type("IfcMapConversion")[0].OrthogonalHeight = 0.012
    mapped = similarity.transform_points(reg.map_from_ifc(model), np.array([[1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(mapped, EXPECTED_MAP_M, atol=1e-6)
    no_map_unit = _georeferenced_model(length_prefix=None, with_map_unit=False)
    np.testing.assert_allclose(
        similarity.transform_points(reg.map_from_ifc(no_map_unit), np.array([[1.0, 2.0, 3.0]])), EXPECTED_MAP_M
    )


def test_world_from_map_brings_map_coordinates_back_into_the_ifc_frame(tmp_path):
    path = tmp_path / "geo.ifc"
    _georeferenced_model(length_prefix="MILLI", scale=0.001).write(str(path))
    model = ifcopenshell.open(str(path))
    back = similarity.transform_points(reg.world_from_map(model), EXPECTED_MAP_M)
    np.testing.assert_allclose(back, [[1.0, 2.0, 3.0]], atol=1e-9)
    result = reg.registration_from_spec(RegistrationSpec("ifc_map_conversion"), ifc_file=model)
    assert result.method == "ifc_map_conversion"
    np.testing.assert_allclose(result.world_from_sfm, reg.world_from_map(model))


def test_a_map_conversion_with_unequal_factors_is_refused_in_the_site_files_words(monkeypatch):
    stretched = np.diag([1.0, 2.0, 1.0, 1.0])  # what an IfcMapConversionScaled with FactorY = 2 gives
    monkeypatch.setattr(reg, "world_from_map", lambda ifc_file: stretched)
    with pytest.raises(ValueError) as info:
        reg.registration_from_spec(RegistrationSpec("ifc_map_conversion"), ifc_file=object())
    assert str(info.value).startswith("registration {'ifc_map_conversion': True} (IfcMapConversionScaled factors): "
                                      "not a similarity")


def test_an_inconsistent_map_scale_is_refused():
    with pytest.raises(ValueError, match="Scale 1 does not convert"):
        reg.map_from_ifc(_georeferenced_model(length_prefix="MILLI", scale=1.0))


def test_a_model_without_map_conversion_is_refused():
    model = ifcopenshell.api.project.create_file(version="IFC4")
    ifcopenshell.api.root.create_entity(model, ifc_class="IfcProject", name="site")
    with pytest.raises(ValueError, match="no IfcMapConversion"):
        reg.map_from_ifc(model)
    with pytest.raises(ValueError, match="needs the IFC model"):
        reg.registration_from_spec(RegistrationSpec("ifc_map_conversion"))


def _room_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A closed 6 x 4 x 3 m box with an inner 1 x 1 x 3 m column (to break the box's symmetries)."""
    import trimesh

    room = trimesh.creation.box(extents=(6.0, 4.0, 3.0))
    column = trimesh.creation.box(extents=(1.0, 1.0, 3.0))
    column.apply_translation((1.5, 0.8, 0.0))
    mesh = trimesh.util.concatenate([room, column])
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def test_icp_recovers_a_small_known_perturbation_despite_noise_and_clutter():
    import trimesh

    vertices, faces = _room_mesh()
    surface, _ = trimesh.sample.sample_surface(trimesh.Trimesh(vertices, faces), 3000, seed=0)
    rng = np.random.default_rng(0)
    observed = surface + rng.normal(0.0, 0.002, surface.shape)  # 2 mm noise
    observed[:150] += rng.uniform(-0.8, 0.8, (150, 3))  # 5 % clutter that is not in the model
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    rotation = Rotation.from_rotvec(np.radians(1.0) * axis).as_matrix()
    # 1 degree, about 5 cm, 0.5 % scale
    perturbation = similarity.similarity_matrix(1.005, rotation, np.array([0.03, -0.03, 0.025]))
    points = similarity.transform_points(perturbation, observed)

    result = reg.refine_icp(points, vertices, faces, np.eye(4), trim_fraction=0.2)

    recovered = result.world_from_sfm @ perturbation  # should be the identity
    scale, rotation, _ = similarity.decompose_similarity(recovered)
    assert result.method == "icp"
    assert abs(scale - 1.0) < 1e-3
    assert _rotation_error_deg(rotation, np.eye(3)) < 0.1
    assert np.abs(similarity.transform_points(recovered, surface) - surface).max() < 0.01
    assert result.rms_m < 0.005
    assert result.inliers.sum() == 2400 and result.inliers[:150].mean() < 0.5


def test_icp_refines_on_top_of_the_given_registration():
    vertices, faces = _room_mesh()
    start = similarity.similarity_matrix(2.0, np.eye(3), np.array([1.0, 2.0, 3.0]))
    points_world = np.array([[3.0, 0.5, 0.2], [-3.0, -1.0, 1.0], [0.5, 2.0, -1.0], [0.0, -2.0, 0.4],
                             [1.0, 1.0, 1.5], [-1.0, 0.0, -1.5], [2.0, -0.5, 1.5], [-2.0, 1.0, -1.5]])
    result = reg.refine_icp(points_world, vertices, faces, start, trim_fraction=0.0)
    np.testing.assert_allclose(result.world_from_sfm, start, atol=1e-9)
    np.testing.assert_allclose(result.residuals_m, 0.0, atol=1e-9)
