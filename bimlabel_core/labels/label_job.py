"""What one batch of photos is: a LabelJob of paths and small values. It travels to Prefect tasks
and keys the batch cache, so it lives apart from the labelling code (bimlabel_core.labels.label_batch) and
its heavy imports: a rerun that finds every batch cached never loads them."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from bimlabel_core.cameras.point_table import POINT_VIEWS_FILE
from bimlabel_core.cameras.poses import read_camera_table
from bimlabel_core.config.site import LabelSettings, RenderSettings
from bimlabel_core.files.digests import digest_of, file_digest
from bimlabel_core.render.base import DEFAULT_AMODAL_MARGIN

BATCH_VERSION = 3
"""Bump when what a batch folder holds changes (2: files named by the whole photo name, every photo
checked to decode; 3: thin layers of distinct elements ordered by exact depth, render.depth_ties), so
folders of older code are labelled again."""


CameraRow = tuple[str, str, int, int, tuple[float, ...], tuple[tuple[float, ...], ...]]
"""A photo's row of a camera table as plain values: (name, model, width, height, params, cam_from_world)."""


@dataclass(frozen=True)
class LabelJob:
    """One batch: which photos, from which model, poses and element states, with which settings."""

    model_folder: str
    """Cached model folder (bim.model_cache.model_cache_folder): its name is a hash of the IFC files."""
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
    backend: str = RenderSettings.backend
    """Renderer backend by name ([render] backend, or the command line's --backend)."""
    min_visible_px: int = LabelSettings.min_visible_px
    """[labels] min_visible_px: fewer visible pixels, no label."""
    min_visib_fract: float = LabelSettings.min_visib_fract
    """[labels] min_visib_fract: a smaller visible share of the full silhouette, no label."""
    amodal_margin: float = DEFAULT_AMODAL_MARGIN
    """Canvas margin of the full silhouettes, a fraction of the image size on each side."""
    tie_tolerance_m: float = RenderSettings.tie_tolerance_m
    """[render] tie_tolerance_m: copies of one element whose surfaces lie this close are a tie, metres."""
    prefer: tuple[str, ...] = RenderSettings.prefer
    """[render] prefer: IFC files whose elements win depth ties first (render.file_priority)."""
    overlay_names: tuple[str, ...] = ()
    """Photos of this batch that also get an overlay JPEG (the only ones decoded, with crops)."""
    crops: bool = LabelSettings.crops
    """[labels] crops: write a classification crop per label (decodes every photo)."""
    crop_margin: float = 0.1
    """Margin around a label's box in its crop, a fraction of the box's size."""
    photo_versions: tuple[tuple[str, str], ...] = ()
    """(photo name, "size:modified time" as listed) of the batch's photos: a photo replaced in its
    folder (or on the server) labels its batch again (its decode check, overlay and crops)."""
    camera_rows: tuple[CameraRow, ...] = ()
    """The rows of the batch's photos in the camera table (camera_rows_by_name): part of the cache key,
    in the order of image_names, so that a changed pose or lens labels the batch again."""
    occlusion: str = LabelSettings.occlusion
    """[labels] occlusion: 'none', 'points' (occluders found from the points of ``points_path``) or
    'multiview' (from the photos of ``neighbours``)."""
    points_path: str = ""
    """The observation's point table (cameras.point_table) in the BIM frame; read when occlusion is 'points'."""
    neighbours: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """(photo, the photos it is compared with: labels.view_neighbours) per photo of the batch, when
    occlusion is 'multiview'; their rows of the camera table and their versions are in camera_rows and
    photo_versions, so that a moved or replaced neighbour labels the batch again."""

    def cache_key(self) -> str:
        """Hash of everything the output depends on (file contents, not their paths or mtimes)."""
        fields = asdict(self)
        for name in ("states_path", "cameras_path", "images_dir", "model_folder", "camera_rows", "points_path"):
            fields.pop(name)
        key = {"version": BATCH_VERSION, "fields": fields, "model": Path(self.model_folder).name,
               "states": file_digest([self.states_path]), "cameras": self._camera_rows()}
        if self.occlusion == "none":
            fields.pop("occlusion")  # the key of a batch without occlusion is what it was before the setting
            fields.pop("neighbours")
        if self.occlusion == "points":
            key["points"] = file_digest([self.points_path, Path(self.points_path).with_name(POINT_VIEWS_FILE)])
        return digest_of(key)

    def batch_folder(self, batches_dir: str | Path) -> Path:
        """Where this batch's output lives in the cache: named by its cache key."""
        return Path(batches_dir) / self.cache_key()[:32]

    def neighbour_names(self) -> list[str]:
        """The photos the batch's photos are compared with that are not in the batch, sorted."""
        own = set(self.image_names)
        return sorted({n for _, names in self.neighbours for n in names} - own)

    def _camera_rows(self) -> list[CameraRow]:
        by_name = {row[0]: row for row in self.camera_rows}
        wanted = [*self.image_names, *self.neighbour_names()]
        rows = [by_name[name] for name in wanted if name in by_name]
        missing = set(wanted) - set(by_name)
        if missing:
            raise ValueError(f"{self.cameras_path}: the batch's job has no camera row for "
                             f"{', '.join(sorted(missing))}")
        return rows


def camera_rows_by_name(cameras_path: str | Path) -> dict[str, CameraRow]:
    """Every photo's row of a camera table (poses.write_camera_table), in the table's order, as plain
    values: what a batch's cache key holds of its poses. The planner reads a table once per observation."""
    rows = {}
    for posed in read_camera_table(cameras_path):
        camera = posed.camera
        rows[posed.name] = (posed.name, camera.model, camera.width, camera.height, tuple(camera.params.tolist()),
                            tuple(tuple(row) for row in posed.cam_from_world.tolist()))
    return rows
