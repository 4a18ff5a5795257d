"""The command line: usage, exit codes, one-line errors."""

import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from bimlabel_core.synth.ifc_builder import ModelBuilder


def bimlabel(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], capture_output=True, text=True,
                          timeout=300)


def test_help_exits_0():
    result = bimlabel("--help")
    assert result.returncode == 0 and "label" in result.stdout and "inspect" in result.stdout


def test_inspect_json_has_the_contract_fields(tmp_path):
    builder = ModelBuilder.new(length_unit="MILLIMETRE")
    builder.box("IfcColumn", "C", (0.0, 0.0, 0.0), (0.4, 0.4, 3.0))
    builder.box("IfcWall", "W", (1.0, 0.0, 0.0), (4.0, 0.2, 3.0))
    result = bimlabel("inspect", "--json", str(builder.write(tmp_path / "m.ifc")))
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["elements"] == 2
    assert summary["by_class"] == {"IfcColumn": 1, "IfcWall": 1}
    assert summary["by_category"] == {"column": 1, "wall": 1}
    assert summary["without_geometry"] == 0 and summary["without_geometry_by_class"] == {}
    np.testing.assert_allclose(summary["bbox_m"], [[0, 0, 0], [5, 0.4, 3]], atol=1e-6)


def make_truncated(tmp_path):
    builder = ModelBuilder.new()
    builder.box("IfcColumn", "C", (0.0, 0.0, 0.0), (0.4, 0.4, 3.0))
    text = builder.write(tmp_path / "full.ifc").read_text()
    path = tmp_path / "truncated.ifc"
    path.write_text(text[: len(text) // 2])
    return path


def make_empty_zip(tmp_path):
    path = tmp_path / "empty.ifczip"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("readme.txt", "no model here")
    return path


def make_not_ifc(tmp_path):
    path = tmp_path / "photo.ifc"
    path.write_bytes(b"\xff\xd8\xff\xe0 not a model")
    return path


def make_no_physical(tmp_path):
    return ModelBuilder.new().write(tmp_path / "spatial_only.ifc")


def make_unknown_schema(tmp_path):
    builder = ModelBuilder.new()
    builder.box("IfcColumn", "C", (0.0, 0.0, 0.0), (0.4, 0.4, 3.0))
    path = builder.write(tmp_path / "schema.ifc")
    path.write_text(path.read_text().replace("FILE_SCHEMA(('IFC4'))", "FILE_SCHEMA(('IFC9'))"))
    return path


@pytest.mark.parametrize("make, problem", [
    (make_truncated, "truncated"),
    (make_empty_zip, "holds no .ifc"),
    (make_not_ifc, "not an IFC file"),
    (make_no_physical, "no physical element"),
    (make_unknown_schema, "schema"),
])
def test_bad_ifc_exits_2_with_one_line_naming_the_file(tmp_path, make, problem):
    path = make(tmp_path)
    result = bimlabel("inspect", str(path))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert path.name in lines[0] and problem in lines[0]
    assert "Traceback" not in result.stderr
