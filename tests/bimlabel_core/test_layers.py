"""The core's packages form the pipeline: none imports a package of a later stage (docs/architecture.md)."""

import ast
from pathlib import Path

import bimlabel_core

CORE = Path(bimlabel_core.__file__).parent

STAGES = ("files", "runtime", "geometry", "config", "storage", "bim", "cameras", "render", "fourd", "labels",
          "dataset", "validation", "reports", "runs", "synth")
"""The packages in pipeline order; the first three are the foundations every stage may use."""


def _imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, at any depth (function bodies, TYPE_CHECKING blocks)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
            if node.module == "bimlabel_core":
                found.extend((node.lineno, f"bimlabel_core.{alias.name}") for alias in node.names)
        elif isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
    return found


def _package_of(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "bimlabel_core" and len(parts) > 1 else None


def test_every_module_of_the_core_lies_in_a_stage_package():
    loose = sorted(p.name for p in CORE.glob("*.py") if p.name != "__init__.py")
    assert loose == []
    packages = sorted(p.name for p in CORE.iterdir() if (p / "__init__.py").is_file())
    assert packages == sorted(STAGES)


def test_no_package_imports_one_of_a_later_stage():
    leaks = []
    for path in sorted(CORE.rglob("*.py")):
        own = path.relative_to(CORE).parts[0]
        if own not in STAGES:
            continue
        for line, module in _imported_modules(path):
            other = _package_of(module)
            if other is not None and other not in STAGES:
                leaks.append(f"{path.relative_to(CORE)}:{line} imports {module}, which is in no stage package")
            elif other is not None and STAGES.index(other) > STAGES.index(own):
                leaks.append(f"{path.relative_to(CORE)}:{line} ({own}) imports {module} of the later stage {other}")
    assert leaks == []


def test_the_core_imports_neither_prefect_nor_the_flows():
    offending = [f"{path.relative_to(CORE)}:{line} imports {module}"
                 for path in sorted(CORE.rglob("*.py")) for line, module in _imported_modules(path)
                 if module.split(".")[0] in ("prefect", "prefect_dask", "flows", "tasks")]
    assert offending == []


def test_the_reader_of_the_imports_sees_function_level_and_package_imports(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("from bimlabel_core import labels\n\ndef f():\n    from bimlabel_core.synth.sfm import run_sfm\n")
    assert [m for _, m in _imported_modules(source)] == [
        "bimlabel_core", "bimlabel_core.labels", "bimlabel_core.synth.sfm"]
