"""What one batch of photos is: a LabelJob of paths and small values. It travels to Prefect tasks
and keys the batch cache, so it lives apart from the labelling code (bimlabel_core.labels.label_batch) and
its heavy imports: a rerun that finds every batch cached never loads them."""

from __future__ import annotations

import threading
from dataclasses import asdict, dataclass
from pathlib import Path

from bimlabel_core.cameras.poses import read_camera_table
from bimlabel_core.files.digests import digest_of, file_digest
from bimlabel_core.render.base import DEFAULT_AMODAL_MARGIN, TIE_TOLERANCE_M

BATCH_VERSION = 2
"""Bump when what a batch folder holds changes (2: files named by the whole photo name, every photo
checked to decode), so folders of older code are labelled again."""


@dataclass(frozen=True)
class LabelJob:
    """One batch: which photos, from which model, poses and element states, with which settings."""

    model_folder: str
    """Cached model folder (cache.model_cache_folder): its name is a hash of the IFC files."""
    states_path: str
    """Parquet with per-element `exists` and `labelled`, rows in element order."""
    cameras_path: str
    """Camera table (poses.write_camera_table) of the observation, in the BIM frame."""
    image_names: tuple[str, ...]
    images_dir: str
    observation_date: str
    site: str
    categories: tuple[str, ...]
    """Label categories in id order (COCO id = position + 1)."""
    backend: str = "numba"
    min_visible_px: int = 100
    min_visib_fract: float = 0.0
    amodal_margin: float = DEFAULT_AMODAL_MARGIN
    tie_tolerance_m: float = TIE_TOLERANCE_M
    prefer: tuple[str, ...] = ()
    """IFC files whose elements win depth ties first (render.file_priority)."""
    overlay_names: tuple[str, ...] = ()
    """Photos of this batch that also get an overlay JPEG (the only ones decoded, with crops)."""
    crops: bool = False
    """Write a classification crop per label (decodes every photo)."""
    crop_margin: float = 0.1
    photo_versions: tuple[tuple[str, str], ...] = ()
    """(photo name, "size:modified time" as listed) of the batch's photos: a photo replaced in its
    folder (or on the server) labels its batch again (its decode check, overlay and crops)."""

    def cache_key(self) -> str:
        """Hash of everything the output depends on (file contents, not their paths or mtimes)."""
        fields = asdict(self)
        for name in ("states_path", "cameras_path", "images_dir", "model_folder"):
            fields.pop(name)
        return digest_of({
            "version": BATCH_VERSION, "fields": fields, "model": Path(self.model_folder).name,
            "states": file_digest([self.states_path]), "cameras": self._camera_rows(),
        })

    def batch_folder(self, batches_dir: str | Path) -> Path:
        """Where this batch's output lives in the cache: named by its cache key."""
        return Path(batches_dir) / self.cache_key()[:32]

    def _camera_rows(self) -> list:
        wanted = set(self.image_names)
        return [row for name, row in _camera_rows_by_name(self.cameras_path).items() if name in wanted]


_CAMERA_TABLES: dict[tuple, tuple[dict, dict[str, list]]] = {}


def posed_images_by_name(cameras_path: str) -> dict:
    """Every photo's PosedImage of a camera table, read once per process for all the batches of an
    observation (keyed by the file's identity, so a rewritten table is read again)."""
    return _camera_table(cameras_path)[0]


def _camera_rows_by_name(cameras_path: str) -> dict[str, list]:
    """The rows of posed_images_by_name as plain values (what a batch's cache key holds)."""
    return _camera_table(cameras_path)[1]


def _camera_table(cameras_path: str) -> tuple[dict, dict[str, list]]:
    stat = Path(cameras_path).stat()
    key = (str(cameras_path), stat.st_mtime_ns, stat.st_size, stat.st_ino)
    with _LOCK:
        table = _CAMERA_TABLES.get(key)
    if table is None:
        posed = {p.name: p for p in read_camera_table(cameras_path)}
        rows = {name: [p.name, p.camera.model, p.camera.width, p.camera.height, p.camera.params.tolist(),
                       p.cam_from_world.tolist()] for name, p in posed.items()}
        table = posed, rows
        with _LOCK:
            if len(_CAMERA_TABLES) >= 8:
                _CAMERA_TABLES.pop(next(iter(_CAMERA_TABLES)))
            _CAMERA_TABLES[key] = table
    return table


_LOCK = threading.Lock()
