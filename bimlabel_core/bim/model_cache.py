"""The triangulated model as Parquet, keyed by the IFC files' contents and the ingest settings, in the
model cache that every run of the user shares (``<user cache folder>/models/``,
bimlabel_core.files.user_cache: published whole, leased while used, least recently used evicted)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bimlabel_core.bim.ifc_model import BimModel, IngestSettings, read_models
from bimlabel_core.config.site import CacheSettings
from bimlabel_core.files.digests import file_digest
from bimlabel_core.files.parquet_tables import read_parquet
from bimlabel_core.files.user_cache import (
    evict,
    hold_entry,
    lease_entry,
    publish_entry,
    record_use,
    user_cache_folder,
)

MODELS_FOLDER = "models"
"""The models' folder below the user cache folder."""


def model_cache_dir(cache: CacheSettings) -> Path:
    """The user's model cache: ``<user cache folder>/models`` (the site's [cache] folder, else
    $BIMLABEL_CACHE_DIR, else the platform's user cache folder)."""
    return user_cache_folder(cache.folder) / MODELS_FOLDER


def model_cache_folder(paths: list[str | Path], settings: IngestSettings, cache_dir: Path) -> Path:
    """The entry of the model of these files and settings in the model cache `cache_dir`."""
    return Path(cache_dir) / f"bim-{file_digest(paths, settings.cache_key())[:24]}"


def is_cached_model(folder: Path) -> bool:
    """Whether the entry `folder` holds a model (entries are published whole: meta.json is there or none)."""
    return (Path(folder) / "meta.json").is_file()


def load_model(paths: list[str | Path], settings: IngestSettings, cache_dir: Path | None,
               size_limit_bytes: int | None = None, hold: bool = False) -> BimModel:
    """read_models through the model cache `cache_dir` (None: no cache), which concurrent processes may
    share: a cached model is read; a new one is triangulated and published (when another process
    published it first, its entry stays: the same model), then least recently used models are evicted
    beyond size_limit_bytes (None: never). hold: keep the entry in use until the process ends
    (bimlabel_core.files.user_cache.hold_entry), for a run that reads its files later."""
    if cache_dir is None:
        return read_models(paths, settings)
    for path in paths:
        if not Path(path).is_file():
            raise ValueError(f"{path}: no such file")
    folder = model_cache_folder(paths, settings, Path(cache_dir))
    if hold:
        hold_entry(folder)
    with lease_entry(folder):
        if is_cached_model(folder):
            return read_cached_model(folder)
        model = read_models(paths, settings)
        publish_entry(folder, lambda tmp: write_cached_model(model, tmp))
        record_use(folder)
        if size_limit_bytes is not None:
            evict(cache_dir, size_limit_bytes, keep=[folder])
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
