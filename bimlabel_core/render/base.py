"""The renderer interface: a scene drawn once per observation, one element-index buffer per photo.

A pixel belongs to the element hit first by the ray through its centre (COLMAP convention: the centre
of the top-left pixel is (0.5, 0.5)) under the camera's own lens model. Backends are chosen by name and
imported only when chosen: `numba` (the default, an exact z-buffer on the CPU), `opengl` (moderngl on EGL:
undistorted pinhole tiles rasterised, then every pixel resolved on its true ray) and `reference` (one
Embree ray per pixel), the truth the others are tested against. A backend whose renderers keep tables
per camera (the numba backend's ray tables) offers a `CameraTables` class in its module: renderers of
several scenes may share one (camera_tables_for), so that each camera's tables are built once.
"""

from __future__ import annotations

import functools
import importlib
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from bimlabel_core.cameras.camera_models import Camera, unsupported_for_rendering
from bimlabel_core.config.site import RenderSettings
from bimlabel_core.render import BACKENDS
from bimlabel_core.render.depth_ties import coordinate_noise_m, copy_groups, element_boxes
from bimlabel_core.runtime.scratch_buffers import ScratchBuffers

NEAR_M = 1e-4
"""Surfaces closer to the camera centre than this (z, metres) are not drawn."""
TIE_TOLERANCE_M = RenderSettings.tie_tolerance_m
"""Copies of one element in two files (depth_ties.copy_groups) tie when their surfaces lie
within this depth along a ray: the element of best (lowest) priority wins, so the label cannot flip
between them under a tiny pose change. Metres; the site file's default ([render] tie_tolerance_m). The
whole rule, coincident surfaces included, is depth_ties'."""
DEFAULT_AMODAL_MARGIN = 1.0
"""Canvas margin for full silhouettes, as a fraction of the image size on each side (bop_toolkit: 1.0)."""


@dataclass(frozen=True)
class Scene:
    """The triangles drawn at one observation: every element that physically exists."""

    vertices_m: npt.NDArray[np.float32]
    """(n, 3) float32 world frame, metres."""
    faces: npt.NDArray[np.int32]
    """(m, 3) int32, each element's faces contiguous."""
    face_element: npt.NDArray[np.int32]
    """(m,) int32 element index of every face (an index into the model's element table)."""
    priority: npt.NDArray[np.int32] | None = None
    """(n_elements,) int32 rank per element for depth ties, lower wins, equal ranks: nearer wins;
    None: all equal (plain nearest surface)."""
    tie_tolerance_m: float = TIE_TOLERANCE_M
    copy_group: npt.NDArray[np.int32] | None = None
    """(n_elements,) int32 copy group per element (depth_ties.copy_groups): surfaces of one group within
    tie_tolerance_m along a ray tie; None: every element is its own group."""

    @classmethod
    def from_model(cls, model, element_mask: npt.NDArray[np.bool_] | None = None,
                   priority: npt.NDArray[np.int32] | None = None,
                   tie_tolerance_m: float = TIE_TOLERANCE_M) -> Scene:
        """The faces of the elements where element_mask is True (all when None); ties go by
        `priority`, by default the element index: the model's source files in the order given, then
        GlobalId, so the first file wins. Copies of one element in two files are found from the
        model's element boxes (depth_ties.copy_groups)."""
        if priority is None:
            priority = np.arange(model.num_elements, dtype=np.int32)
        keep = (np.ones(len(model.faces), bool) if element_mask is None
                else np.asarray(element_mask, bool)[model.face_element])
        files = {name: i for i, name in enumerate(model.source_files)}
        source = np.array([files.get(name, -1) for name in model.column("source_file")], np.int64)
        boxes = element_boxes(model.vertices_m, model.faces, model.face_element, model.num_elements)
        return cls(np.ascontiguousarray(model.vertices_m, np.float32),
                   np.ascontiguousarray(model.faces[keep], np.int32),
                   np.ascontiguousarray(model.face_element[keep], np.int32),
                   None if priority is None else np.ascontiguousarray(priority, np.int32),
                   float(tie_tolerance_m), copy_groups(boxes, source, float(tie_tolerance_m)))

    def priorities(self) -> npt.NDArray[np.int32]:
        """Tie rank of every element index that occurs (all 0 by default)."""
        n = int(self.face_element.max()) + 1 if len(self.face_element) else 0
        if self.priority is None:
            return np.zeros(n, dtype=np.int32)
        if len(self.priority) < n:
            raise ValueError(f"scene priority has {len(self.priority)} entries for {n} elements")
        return self.priority

    def groups(self) -> npt.NDArray[np.int32]:
        """Copy group of every element index that occurs (each its own by default)."""
        n = int(self.face_element.max()) + 1 if len(self.face_element) else 0
        if self.copy_group is None:
            return np.arange(n, dtype=np.int32)
        if len(self.copy_group) < n:
            raise ValueError(f"scene copy_group has {len(self.copy_group)} entries for {n} elements")
        return np.ascontiguousarray(self.copy_group, np.int32)

    @functools.cached_property
    def coordinate_noise_m(self) -> float:
        """How far apart coincident surfaces may lie, metres (depth_ties.coordinate_noise_m)."""
        return coordinate_noise_m(self.vertices_m)

    def element_ranges(self) -> dict[int, tuple[int, int]]:
        """element index -> (first face, end face) of its contiguous run of faces."""
        if len(self.face_element) == 0:
            return {}
        starts = np.flatnonzero(np.r_[True, self.face_element[1:] != self.face_element[:-1]])
        ends = np.r_[starts[1:], len(self.face_element)]
        ids = self.face_element[starts]
        if len(np.unique(ids)) != len(ids):
            raise ValueError("scene faces of one element must be contiguous")
        return {int(e): (int(s), int(t)) for e, s, t in zip(ids, starts, ends, strict=True)}


@dataclass(frozen=True)
class Rendering:
    """What one photo sees."""

    element_index: npt.NDArray[np.int32]
    """(height, width) int32 element index of the first surface along each pixel's ray, -1 for none."""
    depth_m: npt.NDArray[np.float32] | None
    """(height, width) float32 camera-frame z of that surface, metres; inf for none (None when the
    render was asked for no depth)."""
    counted_px: dict[int, int] | None = field(default=None, repr=False)
    """visible_px when the backend counted them already; else counted on first use."""

    @property
    def visible_px(self) -> dict[int, int]:
        """element index -> pixels in element_index."""
        if self.counted_px is None:
            object.__setattr__(self, "counted_px", visible_counts(self.element_index))
        return self.counted_px


class Renderer(Protocol):
    """Prepared once per scene (uploads, acceleration structures); render() once per photo."""

    def render(self, camera: Camera, cam_from_world: npt.ArrayLike, scratch: ScratchBuffers | None = None,
               with_depth: bool = True) -> Rendering:
        """scratch: buffers to draw into, reused from photo to photo (the Rendering's arrays are then
        valid until the next render into the same scratch); a backend may allocate its own instead.
        with_depth=False: the caller needs no depth_m (a backend may leave it None, saving a buffer)."""
        ...

    def full_silhouette_px(self, camera: Camera, cam_from_world: npt.ArrayLike, elements: list[int],
                           margin: float = DEFAULT_AMODAL_MARGIN) -> dict[int, int]:
        """element -> pixels of its projection ignoring occlusion, on a canvas extending the image by
        margin x (width, height) on each side (px_count_all)."""
        ...


def file_priority(model, prefer: tuple[str, ...] = ()) -> npt.NDArray[np.int32]:
    """Tie rank per element: files named in `prefer` first (in that order), then the model's files in
    their order; within a file, the element index."""
    unknown = [name for name in prefer if name not in model.source_files]
    if unknown:
        raise ValueError(f"render.prefer names {unknown}, which are not among the IFC files "
                         f"{list(model.source_files)}")
    order = list(prefer) + [f for f in model.source_files if f not in prefer]
    rank = {name: i for i, name in enumerate(order)}
    files = np.array([rank[f] for f in model.column("source_file")], np.int64)
    return (files * model.num_elements + np.arange(model.num_elements)).astype(np.int32)


def get_renderer(name: str, scene: Scene, camera_tables: object | None = None) -> Renderer:
    """The backend called `name`, prepared for `scene`; its module is imported only now. camera_tables:
    per-camera tables to share with other renderers of the backend (camera_tables_for), or None for the
    renderer's own."""
    backend = getattr(_backend_module(name), BACKENDS[name].split(":")[1])  # _backend_module checks the name
    return backend(scene) if camera_tables is None else backend(scene, camera_tables=camera_tables)


def camera_tables_for(name: str) -> object | None:
    """A new, empty store of per-camera tables that renderers of backend `name` can share (its module's
    `CameraTables`, with a `clear()` method), or None when the backend keeps none."""
    tables = getattr(_backend_module(name), "CameraTables", None)
    return None if tables is None else tables()


def _check_backend(name: str) -> str:
    if name not in BACKENDS:
        raise ValueError(f"renderer backend {name!r} is not known (choose from {', '.join(BACKENDS)})")
    return name


def _backend_module(name: str):
    """The module of backend `name`, imported now; ValueError when a package it needs is missing."""
    try:
        return importlib.import_module(BACKENDS[_check_backend(name)].split(":")[0])
    except ImportError as exc:
        raise ValueError(f"renderer backend {name!r} needs a package that is missing: {exc}") from None


def check_renderable(camera: Camera) -> None:
    reason = unsupported_for_rendering(camera)
    if reason is not None:
        raise ValueError(f"camera model {camera.model!r} cannot be rendered: {reason}")


def canvas_margin_px(camera: Camera, margin: float) -> tuple[int, int]:
    """(mx, my) pixels added on each side for full silhouettes."""
    if not margin >= 0:
        raise ValueError(f"amodal margin must be >= 0, got {margin}")
    return int(round(margin * camera.width)), int(round(margin * camera.height))


def pose_matrix(cam_from_world: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """cam_from_world as a (3, 4) float64 [R | t]; accepts (3, 4) or (4, 4)."""
    matrix = np.asarray(cam_from_world, dtype=np.float64)
    if matrix.shape == (4, 4):
        matrix = matrix[:3]
    if matrix.shape != (3, 4) or not np.isfinite(matrix).all():
        raise ValueError(f"cam_from_world must be a finite 3x4 matrix, got shape {matrix.shape}")
    return matrix


def visible_counts(element_index: npt.NDArray[np.int32]) -> dict[int, int]:
    """element -> pixel count of an index buffer (one parallel histogram pass, no sort)."""
    counts = _histogram_kernel()(np.ascontiguousarray(element_index).reshape(-1))
    ids = np.flatnonzero(counts)
    return {int(i): int(counts[i]) for i in ids}


@functools.cache
def _histogram_kernel():
    """The histogram kernel of visible_counts, made on first use: this module imports numba only when
    pixels are counted."""
    import numba

    from bimlabel_core.runtime.kernel_threads import two_way_kernel

    @two_way_kernel(cache=True)
    def histogram(values):
        top = -1
        for v in values:
            top = max(top, v)
        chunks = 16
        partial = np.zeros((chunks, top + 1), np.int64)
        n = values.shape[0]
        for k in numba.prange(chunks):
            for i in range(k * n // chunks, (k + 1) * n // chunks):
                if values[i] >= 0:
                    partial[k, values[i]] += 1
        return partial.sum(axis=0)

    return histogram
