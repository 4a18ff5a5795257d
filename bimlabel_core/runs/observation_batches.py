"""An observation's photo batches: each one's LabelJob, the photos that get overlays, and the batches an
earlier run labelled from the same inputs (nothing to fetch or render for those)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bimlabel_core.config.site import LabelSettings, Observation, RenderSettings, is_url
from bimlabel_core.dataset.splits import overlay_sample
from bimlabel_core.labels.batch_summary import is_labelled_batch
from bimlabel_core.labels.label_job import LabelJob, camera_rows_by_name
from bimlabel_core.labels.multiview_occlusion import MultiviewSettings
from bimlabel_core.storage.photos import RemoteFile, is_fetched


@dataclass(frozen=True)
class PhotoBatch:
    """One batch of an observation's photos."""

    name: str
    """``<site>-<date>-<k>``, k the batch's number from 0000: its task runs are named by it."""
    job: LabelJob
    """What labelling it takes."""
    folder: str
    """Its folder in the cache, named by the job's cache key (LabelJob.batch_folder)."""
    photos: tuple[RemoteFile, ...]
    """Its photos as the image source listed them (what fetching it downloads)."""
    neighbour_photos: tuple[RemoteFile, ...]
    """The photos of other batches that its photos are compared with (``[labels] occlusion =
    "multiview"``): fetched with it."""
    labelled: bool
    """An earlier run labelled it from the same inputs, and its photos are still where the dataset takes
    them from (a remote source's in the photo cache): nothing to fetch or render."""


@dataclass(frozen=True)
class ObservationBatches:
    """The photo batches of one observation, in order, and where they are."""

    date: str
    """The observation's date, YYYY-MM-DD."""
    batches: tuple[PhotoBatch, ...]
    """Posed photos found on the image source, in the camera table's order, batch_size at a time."""
    missing: tuple[tuple[str, str], ...]
    """(photo, reason) of posed photos that the image source does not have."""
    posed: int
    """Photos the reconstruction posed (found or not)."""
    images_dir: str
    """Where the batches read their photos: the image folder itself, or for a remote one the photo cache."""
    images_in_cache: bool
    """The image folder is remote: its photos are fetched into ``images_dir`` first."""
    batches_dir: str
    """The cache folder of the batch folders (each named by its job's cache key)."""

    @property
    def to_label(self) -> list[PhotoBatch]:
        """The batches to fetch and label in this run."""
        return [batch for batch in self.batches if not batch.labelled]

    @property
    def labelled_folders(self) -> list[str]:
        """The folders of the batches an earlier run labelled, in batch order."""
        return [batch.folder for batch in self.batches if batch.labelled]

    def in_order(self, earlier: Sequence[dict], labelled: Sequence[dict]) -> list[dict]:
        """Batch results in batch order, from those of :attr:`labelled_folders` (`earlier`) and of
        :attr:`to_label` (`labelled`), each in its own order."""
        earlier_results, labelled_results = iter(earlier), iter(labelled)
        return [next(earlier_results) if batch.labelled else next(labelled_results) for batch in self.batches]


def observation_batches(site_name: str, observation: Observation, labels: LabelSettings, render: RenderSettings,
                        model_folder: str, categories: Sequence[str], states_path: str, cameras_path: str,
                        posed: Sequence[str], listed: Sequence[RemoteFile], cache: str | Path,
                        points_path: str = "") -> ObservationBatches:
    """Split the observation's posed photos into batches of ``render.batch_size`` and say which are done.

    Parameters
    ----------
    labels, render
        The site's [labels] and [render] settings (render's backend and batch size as the run chose).
    model_folder, categories, states_path, cameras_path
        The model cache folder, the label categories in id order, the observation's element states and
        camera table.
    posed, listed
        The photo names the camera table poses (its order), and the photos the image source lists.
    cache
        OUT/<name>/cache.
    points_path
        The observation's point table (cameras.point_table), which ``[labels] occlusion = "points"`` reads.
    """
    cache, date = Path(cache), observation.date.isoformat()
    remote = is_url(observation.images)
    images_dir = str(cache / "images" / date) if remote else observation.images
    batches_dir = cache / "batches"
    by_name = {photo.name: photo for photo in listed}
    names = [name for name in posed if name in by_name]
    overlays = overlay_sample(names)
    rows = camera_rows_by_name(cameras_path)
    neighbours = {}
    if labels.occlusion == "multiview":
        from bimlabel_core.labels.view_neighbours import view_neighbours

        neighbours = view_neighbours(names, [np.array(rows[n][5]) for n in names], MultiviewSettings.neighbours)
    batches = []
    for start in range(0, len(names), render.batch_size):
        batch = names[start:start + render.batch_size]
        compared = {n: neighbours[n] for n in batch} if neighbours else {}
        others = sorted({m for ns in compared.values() for m in ns} - set(batch))
        wanted = set(batch) | set(others)
        job = LabelJob(model_folder=model_folder, states_path=states_path, cameras_path=cameras_path,
                       image_names=tuple(batch), images_dir=images_dir, observation_date=date, site=site_name,
                       categories=tuple(categories), backend=render.backend, min_visible_px=labels.min_visible_px,
                       min_visib_fract=labels.min_visib_fract, overlay_names=tuple(n for n in batch if n in overlays),
                       crops=labels.crops, prefer=render.prefer, tie_tolerance_m=render.tie_tolerance_m,
                       photo_versions=tuple((n, f"{by_name[n].size}:{by_name[n].modified_us}")
                                            for n in [*batch, *others]),
                       camera_rows=tuple(row for name, row in rows.items() if name in wanted),
                       occlusion=labels.occlusion, points_path=points_path,
                       neighbours=tuple(compared.items()))
        photos = tuple(by_name[n] for n in batch)
        folder = job.batch_folder(batches_dir)
        labelled = is_labelled_batch(folder) and (
            not remote or all(is_fetched(photo, images_dir) for photo in photos))
        batches.append(PhotoBatch(f"{site_name}-{date}-{start // render.batch_size:04d}", job, str(folder), photos,
                                  tuple(by_name[n] for n in others), labelled))
    missing = tuple((name, "photo missing on the image source") for name in posed if name not in by_name)
    return ObservationBatches(date, tuple(batches), missing, len(posed), images_dir, remote, str(batches_dir))
