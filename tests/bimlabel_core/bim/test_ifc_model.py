"""BIM ingestion: real sample files, the federated Schependomlaan model, built test models, the cache."""

import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import trimesh

from bimlabel_core.bim.categories import read_category_config
from bimlabel_core.bim.ifc_model import IngestSettings, open_ifc, physical_elements, read_models
from bimlabel_core.bim.model_cache import load_model, model_cache_folder
from bimlabel_core.bim.model_summary import summarise_model
from bimlabel_core.synth.ifc_builder import ModelBuilder, frame_building

SAMPLES = ["AC20-FZK-Haus.ifc", "IfcOpenHouse_IFC4.ifc", "Office_A_20110811.ifc",
           "construction-scheduling-task.ifc", "duplex.ifc", "tekla_mini_project.ifc"]


def element_mesh(model, index: int) -> trimesh.Trimesh:
    faces = model.faces[model.face_element == index]
    return trimesh.Trimesh(model.vertices_m.astype(np.float64), faces, process=True)


def exact_class_counts(path: Path) -> Counter:
    return Counter(e.is_a() for e in physical_elements(open_ifc(path)))


@pytest.mark.parametrize("name", SAMPLES)
def test_every_sample_ingests_with_each_class_counted_or_listed(shared_data, name):
    path = shared_data / "ifc" / "samples" / name
    summary = summarise_model(read_models([path]))
    expected = exact_class_counts(path)
    for ifc_class, count in expected.items():
        missing = (summary["without_geometry_by_class"].get(ifc_class, 0)
                   + summary["without_representation_by_class"].get(ifc_class, 0))
        assert summary["by_class"].get(ifc_class, 0) == count - missing, ifc_class
    assert summary["elements"] > 0
    assert "IfcOpeningElement" not in summary["by_class"]
    assert "IfcSpace" not in summary["by_class"]


def test_schependomlaan_files_each_ingest(schependomlaan_files):
    for path in schependomlaan_files:
        model = read_models([path])
        expected = exact_class_counts(path)
        got = Counter(c for c, s in zip(model.column("ifc_class"), model.column("geometry_status"),
                                        strict=True) if s == "ok")
        listed = Counter(c for c, s in zip(model.column("ifc_class"), model.column("geometry_status"),
                                           strict=True) if s != "ok")
        for ifc_class, count in expected.items():
            assert got[ifc_class] + listed[ifc_class] == count, (path.name, ifc_class)


def test_schependomlaan_federates_into_one_building_in_metres(schependomlaan_model):
    (x0, y0, z0), (x1, y1, z1) = schependomlaan_model.bbox_m()
    assert 20 < x1 - x0 < 26 and 19 < y1 - y0 < 25 and 11 < z1 - z0 < 15
    assert len(schependomlaan_model.source_files) == 13
    assert len(set(schependomlaan_model.column("global_id"))) == schependomlaan_model.num_elements


def test_global_ids_shared_by_two_files_are_kept_once_with_a_warning(schependomlaan_files,
                                                                    schependomlaan_model):
    by_name = {p.name: p for p in schependomlaan_files}
    vebo = {e.GlobalId for e in open_ifc(by_name["ROOT-Vebo.ifczip"]).by_type("IfcElement")}
    lintels = {e.GlobalId for e in
               open_ifc(by_name["ROOT-lateien_en_geveldragers.ifczip"]).by_type("IfcElement")}
    both = vebo & lintels
    assert len(both) >= 30
    shared = {w.split()[1] for w in schependomlaan_model.warnings
              if "ROOT-Vebo.ifczip and ROOT-lateien_en_geveldragers.ifczip with the same geometry" in w}
    assert shared == both
    rows = dict(zip(schependomlaan_model.column("global_id"), schependomlaan_model.column("source_file"),
                    strict=True))
    assert all(rows[gid] == "ROOT-Vebo.ifczip" for gid in both)


def test_column_mesh_is_watertight_with_its_volume(tmp_path):
    builder = ModelBuilder.new(length_unit="MILLIMETRE")
    builder.box("IfcColumn", "C1", (1.0, 2.0, 0.0), (0.4, 0.4, 3.0))
    model = read_models([builder.write(tmp_path / "column.ifc")])
    mesh = element_mesh(model, 0)
    assert mesh.is_watertight
    np.testing.assert_allclose(mesh.volume, 0.48, rtol=1e-6)
    np.testing.assert_allclose(model.bbox_m(), [[1.0, 2.0, 0.0], [1.4, 2.4, 3.0]], atol=1e-6)
    assert model.column("category") == ["column"]
    assert model.vertices_m.dtype == np.float32 and model.faces.dtype == np.int32


def test_wall_opening_volume_is_subtracted(tmp_path):
    builder = ModelBuilder.new()
    wall = builder.box("IfcWall", "W", (0.0, 0.0, 0.0), (4.0, 0.2, 3.0))
    builder.opening(wall, (1.0, -0.1, 1.0), (1.0, 0.4, 1.0))
    model = read_models([builder.write(tmp_path / "wall.ifc")])
    assert model.num_elements == 1  # the opening itself is never an element
    mesh = element_mesh(model, 0)
    assert mesh.is_watertight
    np.testing.assert_allclose(mesh.volume, 4.0 * 0.2 * 3.0 - 1.0 * 0.2 * 1.0, rtol=1e-6)


def test_default_categories_follow_the_paper(tmp_path):
    builder = ModelBuilder.new()
    out = frame_building(builder)
    model = read_models([builder.write(tmp_path / "frame.ifc")])
    counts = Counter(model.column("category"))
    for category in ("column", "wall", "slab", "roof", "stair", "beam", "formwork"):
        assert counts[category] == len(out[category]), category


def test_user_rules_come_before_the_defaults(tmp_path):
    rules = tmp_path / "categories.toml"
    rules.write_text('[[rule]]\nifc_class = "IfcColumn"\nname = "^C1-"\ncategory = "ignore"\n'
                     '[[rule]]\nifc_class = "IfcBeam"\ncategory = "girder"\n')
    config = read_category_config(rules)
    assert config.categories[-1] == "girder" and config.category_id("column") == 1
    builder = ModelBuilder.new()
    frame_building(builder)
    model = read_models([builder.write(tmp_path / "frame.ifc")], IngestSettings(categories=config))
    by_name = dict(zip(model.column("name"), model.column("category"), strict=True))
    assert by_name["C1-00"] == "" and by_name["C0-00"] == "column" and by_name["B0-0"] == "girder"


def test_bad_rule_file_names_the_file(tmp_path):
    rules = tmp_path / "bad.toml"
    rules.write_text('[[rule]]\nifc_class = "IfcColumn"\n')
    with pytest.raises(ValueError, match="bad.toml: rule 1: no 'category'"):
        read_category_config(rules)


def test_different_geometry_under_one_global_id_is_an_error_unless_a_file_wins(tmp_path):
    paths = []
    for i, x in enumerate((0.0, 1.0)):
        builder = ModelBuilder.new()
        column = builder.box("IfcColumn", "C", (x, 0.0, 0.0), (0.4, 0.4, 3.0))
        column.GlobalId = "0123456789012345678901"
        paths.append(builder.write(tmp_path / f"m{i}.ifc"))
    with pytest.raises(ValueError, match="m0.ifc and m1.ifc with different geometry"):
        read_models(paths)
    model = read_models(paths, IngestSettings(duplicate_priority=("m1.ifc",)))
    assert model.column("source_file") == ["m1.ifc"]
    np.testing.assert_allclose(model.bbox_m()[0], [1.0, 0.0, 0.0], atol=1e-6)


def test_cache_hit_is_fast_and_equal(shared_data, tmp_path):
    paths = [shared_data / "ifc" / "samples" / "tekla_mini_project.ifc"]  # ~8 s cold: a robust ratio
    settings = IngestSettings()
    start = time.perf_counter()
    first = load_model(paths, settings, tmp_path)
    cold = time.perf_counter() - start
    start = time.perf_counter()
    second = load_model(paths, settings, tmp_path)
    warm = time.perf_counter() - start
    assert (model_cache_folder(paths, settings, tmp_path) / "meta.json").is_file()
    assert cold / warm >= 20
    np.testing.assert_array_equal(first.vertices_m, second.vertices_m)
    np.testing.assert_array_equal(first.faces, second.faces)
    np.testing.assert_array_equal(first.face_element, second.face_element)
    assert first.elements.equals(second.elements)


def write_ifc_text(path: Path, data: str) -> Path:
    header = ("ISO-10303-21;\nHEADER;\nFILE_DESCRIPTION(('ViewDefinition [CoordinationView]'),'2;1');\n"
              "FILE_NAME('x.ifc','2020-01-01T00:00:00',(''),(''),'','','');\nFILE_SCHEMA(('IFC4'));\nENDSEC;\n")
    path.write_text(f"{header}DATA;\n{data}\nENDSEC;\nEND-ISO-10303-21;\n")
    return path


@pytest.mark.parametrize("data", ["#1=IFCWALL(garbage((((;", "#1=IFCWALL('0bL2FK4Gv6XBe5$G3Z2Gyz',$,$;",
                                  "#1=IFCNOSUCHTHING('x');"])
def test_a_syntax_error_anywhere_is_refused_naming_the_file(tmp_path, data):
    path = write_ifc_text(tmp_path / "broken.ifc", data)
    with pytest.raises(ValueError, match=rf"^{tmp_path}/broken.ifc: cannot parse IFC: "):
        open_ifc(path)


def test_a_broken_ifc_inside_an_ifczip_is_refused_naming_the_archive(tmp_path):
    import zipfile

    text = write_ifc_text(tmp_path / "m.ifc", "#1=IFCWALL(garbage((((;")
    archive = tmp_path / "m.ifczip"
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.write(text, "m.ifc")
    with pytest.raises(ValueError, match=rf"^{archive}: cannot parse IFC: "):
        open_ifc(archive)


def make_bomb(path: Path, mib: int) -> Path:
    import zipfile

    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf, zf.open("bomb.ifc", "w") as fh:
        fh.write(b"ISO-10303-21;\n")
        for _ in range(mib):
            fh.write(b" " * (1 << 20))
        fh.write(b"END-ISO-10303-21;\n")
    return path


def test_an_ifczip_bomb_is_refused_before_it_is_expanded(tmp_path):
    import resource

    bomb = make_bomb(tmp_path / "bomb.ifczip", 400)
    assert bomb.stat().st_size < 1 << 20
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with pytest.raises(ValueError, match=rf"^{bomb}: bomb.ifc expands to .* beyond the limit"):
        open_ifc(bomb)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100 * 1024  # KiB: nothing held whole


def test_the_size_and_the_ratio_limits_each_refuse(tmp_path):
    from bimlabel_core.bim.ifc_model import ZipLimits

    bomb = make_bomb(tmp_path / "bomb.ifczip", 8)
    with pytest.raises(ValueError, match="beyond the limit of 4 MiB"):
        open_ifc(bomb, ZipLimits(max_bytes=4 * 2**20, max_ratio=1e9))
    with pytest.raises(ValueError, match="or 200x its compressed size"):
        open_ifc(bomb, ZipLimits(max_bytes=2**40, max_ratio=200))
    with pytest.raises(ValueError, match="cannot parse IFC"):  # within both limits: it is expanded and parsed
        open_ifc(bomb, ZipLimits(max_bytes=2**40, max_ratio=1e9))


def test_real_ifczip_files_are_within_the_default_limits(schependomlaan_files):
    for path in schependomlaan_files[:3]:
        assert open_ifc(path).schema == "IFC2X3"
