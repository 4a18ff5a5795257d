"""The triangulated model as Parquet, keyed by the IFC files' contents and the ingest settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bimlabel_core.bim.ifc_model import BimModel, IngestSettings, read_models
from bimlabel_core.files.atomic_files import write_folder_atomically
from bimlabel_core.files.digests import file_digest
from bimlabel_core.files.parquet_tables import read_parquet


def model_cache_folder(paths: list[str | Path], settings: IngestSettings, cache_dir: Path) -> Path:
    return cache_dir / f"bim-{file_digest(paths, settings.cache_key())[:24]}"


def load_model(paths: list[str | Path], settings: IngestSettings, cache_dir: Path | None) -> BimModel:
    """read_models through a cache under cache_dir (None: no cache)."""
    if cache_dir is None:
        return read_models(paths, settings)
    for path in paths:
        if not Path(path).is_file():
            raise ValueError(f"{path}: no such file")
    folder = model_cache_folder(paths, settings, Path(cache_dir))
    if (folder / "meta.json").is_file():
        return read_cached_model(folder)
    model = read_models(paths, settings)
    write_folder_atomically(folder, lambda tmp: write_cached_model(model, tmp))
    return model


def write_cached_model(model: BimModel, folder: Path) -> None:
    pq.write_table(model.elements, folder / "elements.parquet")
    vertices = pa.table({axis: model.vertices_m[:, i] for i, axis in enumerate("xyz")})
    faces = pa.table({
        "a": model.faces[:, 0], "b": model.faces[:, 1], "c": model.faces[:, 2], "element": model.face_element,
    })
    pq.write_table(vertices, folder / "vertices.parquet")
    pq.write_table(faces, folder / "faces.parquet")
    meta = {"source_files": list(model.source_files), "warnings": list(model.warnings)}
    (folder / "meta.json").write_text(json.dumps(meta, indent=1, sort_keys=True))


def read_cached_model(folder: Path) -> BimModel:
    meta = json.loads((folder / "meta.json").read_text())
    vertices = read_parquet(folder / "vertices.parquet")
    faces = read_parquet(folder / "faces.parquet")
    return BimModel(
        elements=read_parquet(folder / "elements.parquet"),
        vertices_m=np.stack([vertices.column(a).to_numpy() for a in "xyz"], axis=1).astype(np.float32),
        faces=np.stack([faces.column(c).to_numpy() for c in "abc"], axis=1).astype(np.int32),
        face_element=faces.column("element").to_numpy().astype(np.int32),
        source_files=tuple(meta["source_files"]),
        warnings=tuple(meta["warnings"]),
    )
