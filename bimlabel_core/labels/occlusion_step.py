"""The occlusion step of a batch (``[labels] occlusion``): between the render and the labels of a photo,
the pixels that something the BIM does not hold hides are taken out of its element index, and each label
gets a score. One class per method, each with ``hide`` and ``scores``; :func:`occlusion_step` picks it."""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from pathlib import Path

import numpy as np

from bimlabel_core.cameras.camera_models import rescaled
from bimlabel_core.cameras.point_table import POINT_VIEWS_FILE, read_point_table, read_point_views
from bimlabel_core.files.image_header import read_photo
from bimlabel_core.labels.label_job import LabelJob
from bimlabel_core.labels.labelling_state import LabellingState
from bimlabel_core.labels.multiview_occlusion import MultiviewSettings, View, confirmed_share, photo_consistency
from bimlabel_core.labels.occluder_points import OcclusionSettings, label_scores, occluder_mask, point_evidence
from bimlabel_core.labels.reduced_size import reduction


class PointsOcclusion:
    """``occlusion = "points"``: the observation's reliable points against each photo's rendered depth."""

    def __init__(self, job: LabelJob, settings: OcclusionSettings | None = None):
        settings = settings or OcclusionSettings()
        if not job.points_path or not Path(job.points_path).is_file():
            raise ValueError(f'[labels] occlusion = "points": the observation {job.observation_date} has no point '
                             f"table ({job.points_path or 'none given'})")
        self.settings = settings
        cloud = read_point_table(job.points_path)
        reliable = cloud.reliable(settings.min_track_length, settings.max_error_px)
        row = np.cumsum(reliable) - 1  # a point's row among the reliable ones
        self.points_world = cloud.xyz_m[reliable]
        views = read_point_views(Path(job.points_path).with_name(POINT_VIEWS_FILE), set(job.image_names))
        self.views = {name: row[rows[reliable[rows]]] for name, rows in views.items()}

    def _seen_by(self, name: str) -> np.ndarray | None:
        """(n,) bool: the points photo `name` observes; None where the reconstruction gives no tracks."""
        if not self.views:
            return None
        seen = np.zeros(len(self.points_world), bool)
        seen[self.views.get(name, np.zeros(0, np.int64))] = True
        return seen

    def hide(self, name: str, photo: Path, pose, index: np.ndarray, depth_m: np.ndarray, renderer,
             state: LabellingState):
        """Set the pixels of index that an occluder hides to -1 (in place); returns what scores() needs."""
        evidence = point_evidence(pose.camera, pose.cam_from_world, self.points_world, index, depth_m,
                                  self.settings, self._seen_by(name))
        if len(evidence.occluder_px):
            factor = reduction(pose.camera.width, pose.camera.height, self.settings.work_px)
            with state.decode_slot:
                image = read_photo(photo, reduced=factor)
            with state.compute_slots.slot():
                index[occluder_mask(image, factor, index, evidence, self.settings)] = -1
        return evidence

    def scores(self, evidence, index: np.ndarray, elements) -> dict[int, float | None]:
        """Per label: the share of the points on its pixels that confirm the BIM surface."""
        return label_scores(evidence, index, elements)


class MultiviewOcclusion:
    """``occlusion = "multiview"``: each photo against its neighbours (job.neighbours)."""

    VIEWS_KEPT = 12
    """Decoded photos (and their reduced depth) kept for the next photos of the batch: a photo that is one
    photo's own and another's neighbour is decoded once."""

    def __init__(self, job: LabelJob, poses: dict, settings: MultiviewSettings | None = None):
        self.settings, self.poses = settings or MultiviewSettings(), poses
        self.images_dir = Path(job.images_dir)
        self.neighbours = dict(job.neighbours)
        self._views: OrderedDict[str, View | None] = OrderedDict()

    def _view(self, name: str, renderer, state: LabellingState, with_depth: bool) -> View | None:
        """The photo as a View (None: it is missing, does not decode, or has no pose: left out), decoded
        once for the batch; its small depth rendered the first time a photo compares with it."""
        if name in self._views:
            self._views.move_to_end(name)
            view = self._views[name]
        else:
            view = self._views[name] = self._decoded(name, state)
            while len(self._views) > self.VIEWS_KEPT:
                self._views.popitem(last=False)
        if view is not None and with_depth and view.depth_m is None:
            camera = view.camera
            f = reduction(camera.width, camera.height, self.settings.depth_px)
            small = rescaled(camera, -(-camera.width // f), -(-camera.height // f))
            with state.compute_slots.slot():
                depth = np.array(renderer.render(small, view.cam_from_world, with_depth=True).depth_m)
            view = self._views[name] = dataclasses.replace(view, depth_m=depth)
        return view

    def _decoded(self, name: str, state: LabellingState) -> View | None:
        pose = self.poses.get(name)
        path = self.images_dir / name
        if pose is None or not path.is_file():
            return None
        factor = reduction(pose.camera.width, pose.camera.height, self.settings.work_px)
        try:
            with state.decode_slot:
                image = read_photo(path, reduced=factor)
        except ValueError:
            return None
        return View(image, factor, pose.camera, pose.cam_from_world)

    def hide(self, name: str, photo: Path, pose, index: np.ndarray, depth_m: np.ndarray, renderer,
             state: LabellingState):
        """Set the pixels of index that an occluder hides to -1 (in place); returns the Consistency (None:
        no neighbour could be compared)."""
        own = self._view(name, renderer, state, with_depth=False)
        others = [v for v in (self._view(n, renderer, state, with_depth=True) for n in self.neighbours.get(name, ()))
                  if v is not None]
        if own is None or not others:
            return None
        with state.compute_slots.slot():
            consistency = photo_consistency(own, index, depth_m, others, self.settings)
            index[consistency.occluded(index.shape[1], index.shape[0])] = -1
        return consistency

    def scores(self, consistency, index: np.ndarray, elements) -> dict[int, float | None]:
        """Per label: the share of its pixels that another view confirms (None: no neighbour to tell)."""
        if consistency is None:
            return {int(e): None for e in elements}
        return confirmed_share(consistency, index, elements)


def occlusion_step(job: LabelJob, poses: dict) -> PointsOcclusion | MultiviewOcclusion | None:
    """The job's occlusion step; None for 'none'."""
    if job.occlusion == "points":
        return PointsOcclusion(job)
    if job.occlusion == "multiview":
        return MultiviewOcclusion(job, poses)
    if job.occlusion != "none":
        raise ValueError(f"[labels] occlusion {job.occlusion!r} is not one of none, points, multiview")
    return None
