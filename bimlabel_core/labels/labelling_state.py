"""What a labelling process keeps from one photo batch to the next, in one LabellingState.

The labelling entry point (tasks.render) makes one per process and passes it to every batch
(label_batch.run_label_job); batches labelled at once by several threads of the process share it. It holds
the models and renderers already built, so that an observation's scene is prepared once and not per
batch, each photo in flight's full-size buffers, and the slots that bound what the threads do at once:
photos in flight, decode checks, full decodes and the cores a photo's kernels use.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from bimlabel_core.bim.model_cache import read_cached_model
from bimlabel_core.cameras.poses import ImagePose, read_camera_table
from bimlabel_core.files.digests import file_digest
from bimlabel_core.labels.label_job import LabelJob
from bimlabel_core.render.base import Renderer, Scene, camera_tables_for, file_priority, get_renderer
from bimlabel_core.runtime.kernel_threads import PhotoComputeSlots
from bimlabel_core.runtime.malloc_heap import release_free_heap
from bimlabel_core.runtime.scratch_buffers import ScratchBuffers

PHOTOS_IN_FLIGHT = 2
"""Photos in flight per process, whatever the number of batch threads: two keep the cores busy (on two
cores each renders on its own core; on more, one renders while the other writes its PNGs); more would
only hold more full-size buffers (kernel_threads.PhotoComputeSlots)."""
CHECKS_AT_ONCE = 2
"""Decode checks running at once per process, whatever the number of batch threads: each holds a
photo's file (~8 MB for a 20 MP JPEG), and for a PNG or TIFF its full-size grey pixels (20 MB)."""
CAMERA_TABLES_KEPT = 8
"""Camera tables kept (each photo's pose and lens, by name), the oldest forgotten first: one per
observation being labelled, with room for the observations of a run that overlap."""
RENDERERS_KEPT = 6
"""Renderers kept, the oldest forgotten first. An observation labels through two (its tie order, and the
reversed one that finds the pixels a tie decided for its overlay photos); six keep those of three
observations, so that the batches of one observation still running while the next one starts, or a
Dask worker serving batches of several, do not build a scene again, while a long run does not keep the
scenes of all its observations."""


class LabellingState:
    """Models, renderers, photo buffers and slots of one labelling process; safe across threads.

    Parameters
    ----------
    photos_in_flight : int
        Photos labelled at once (each holds one ScratchBuffers while it is).
    checks_at_once : int
        Decode checks running at once.
    renderers_kept : int
        Renderers kept between batches, the oldest forgotten first.
    camera_tables_kept : int
        Camera tables kept between batches, the oldest forgotten first.
    """

    def __init__(self, photos_in_flight: int = PHOTOS_IN_FLIGHT, checks_at_once: int = CHECKS_AT_ONCE,
                 renderers_kept: int = RENDERERS_KEPT, camera_tables_kept: int = CAMERA_TABLES_KEPT):
        self.renderers_kept = renderers_kept
        self.camera_tables_kept = camera_tables_kept
        self._tables_lock = threading.Lock()
        self._camera_tables: dict[tuple, dict[str, ImagePose]] = {}
        self._lock = threading.Lock()
        """Guards the models and renderers: a batch that needs one being built waits for it."""
        self._models: dict[str, object] = {}
        self._renderers: dict[tuple, Renderer] = {}
        self._ray_tables: dict[str, object | None] = {}
        """Per backend, the per-camera tables its renderers share (render.base.camera_tables_for): a
        camera's rays are built once for every scene it sees, not once per renderer."""
        self._scratch = tuple(ScratchBuffers() for _ in range(photos_in_flight))
        self._free_scratch: queue.Queue[ScratchBuffers] = queue.Queue()
        for scratch in self._scratch:
            self._free_scratch.put(scratch)  # a photo in flight holds one; its buffers serve the next photo
        self.decode_slot = threading.Lock()
        """One photo decoded at full size (overlay, crops) at a time: a 20 MP photo is 60 MB as pixels."""
        self.check_slots = threading.BoundedSemaphore(checks_at_once)
        """Held by each running decode check (label_batch.decode_checks)."""
        self.compute_slots = PhotoComputeSlots()
        """Around each photo's kernels: how many cores they get."""

    def posed_images(self, cameras_path: str) -> dict[str, ImagePose]:
        """Every photo's ImagePose of a camera table by name, read once for all the batches of an
        observation. Keyed by the file's identity (path, modification time, size, inode), so a rewritten
        table is read again."""
        stat = Path(cameras_path).stat()
        key = (str(cameras_path), stat.st_mtime_ns, stat.st_size, stat.st_ino)
        with self._tables_lock:
            table = self._camera_tables.get(key)
        if table is None:  # read outside the lock: batches of other observations need not wait for it
            table = {posed.name: posed for posed in read_camera_table(cameras_path)}
            with self._tables_lock:
                if len(self._camera_tables) >= self.camera_tables_kept:
                    self._camera_tables.pop(next(iter(self._camera_tables)))
                self._camera_tables[key] = table
        return table

    def model(self, folder: str):
        """The cached model folder's BimModel, read once by this state."""
        with self._lock:
            if folder not in self._models:
                self._models[folder] = read_cached_model(Path(folder))
            return self._models[folder]

    def renderer(self, job: LabelJob, model, exists: np.ndarray, reversed_ties: bool = False) -> Renderer:
        """One renderer per (model, element states, backend, tie rule): per-observation work (scene,
        camera ray grids) is done once, not per batch or photo. exists: (n_elements,) bool, the elements
        drawn; reversed_ties: the opposite tie order, to find which pixels a tie decided (clash listing)."""
        key = (job.model_folder, file_digest([job.states_path]), job.backend, job.tie_tolerance_m, job.prefer,
               reversed_ties)
        with self._lock:
            if key not in self._renderers:
                if len(self._renderers) >= self.renderers_kept:
                    self._renderers.pop(next(iter(self._renderers)))  # a batch rendering with it keeps its own
                priority = file_priority(model, job.prefer)
                scene = Scene.from_model(model, exists, priority=-priority if reversed_ties else priority,
                                         tie_tolerance_m=job.tie_tolerance_m)
                if job.backend not in self._ray_tables:
                    self._ray_tables[job.backend] = camera_tables_for(job.backend)
                self._renderers[key] = get_renderer(job.backend, scene, self._ray_tables[job.backend])
            return self._renderers[key]

    @property
    def renderers_held(self) -> int:
        """Renderers this state keeps now."""
        with self._lock:
            return len(self._renderers)

    @contextmanager
    def photo_slot(self) -> Iterator[ScratchBuffers]:
        """Around one photo in flight: waits for a free slot and yields its buffers (valid until the
        block ends). On leaving, the free pages of the heap go back to the system: what the photo's
        buffers left free (malloc_heap)."""
        scratch = self._free_scratch.get()
        try:
            yield scratch
        finally:
            self._free_scratch.put(scratch)
            release_free_heap()

    def release(self) -> None:
        """Forget the models, renderers, camera ray tables and photo buffers kept between batches, and
        give the freed heap back: for when no batch is running and none is about to (after a run's last
        batch, before the dataset is written). About 800 MB for a 20 MP distorted camera. The state
        stays usable: the next batch builds what it needs again."""
        with self._lock:
            self._models.clear()
            self._renderers.clear()
            ray_tables = [tables for tables in self._ray_tables.values() if tables is not None]
        with self._tables_lock:
            self._camera_tables.clear()
        for scratch in self._scratch:
            scratch.clear()
        for tables in ray_tables:
            tables.clear()
        release_free_heap()
