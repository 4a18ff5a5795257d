"""Unmodelled occluders found from the reconstruction's points (``[labels] occlusion = "points"``).

A real point that lies well in front of the rendered BIM surface at its pixel shows that something the
BIM does not hold (a crane, a truck, a worker) stands between the camera and the element there: the
surface is hidden at that pixel whether or not the photo is one of the point's own views. Points on the
rendered surface show that it is seen. The two kinds seed a watershed over the photo (decoded at reduced
size), which grows them along its edges into an occluder mask; element pixels far from every occluder
point are seeded as surface, so that a region without points never floods.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from bimlabel_core.cameras.camera_models import Camera, img_from_cam
from bimlabel_core.labels.reduced_size import check_reduced, sampled_pixels, to_full_size

OCCLUDER, SURFACE = 2, 1
"""Watershed marker values."""


@dataclass(frozen=True)
class OcclusionSettings:
    """How points decide and masks grow."""

    margin_m: float = 0.15
    """A point is in front of the surface when nearer than the rendered depth less this many metres ..."""
    margin_fraction: float = 0.02
    """... plus this share of the depth (SfM points' depth error grows with distance)."""
    min_track_length: int = 3
    """Points seen by fewer photos are left out (two-view points are the noisiest)."""
    max_error_px: float = 2.0
    """Points with a larger mean reprojection error are left out."""
    reach: float = 0.06
    """An occluder mask reaches at most this share of the image diagonal from its nearest occluder point."""
    work_px: int = 1024
    """The photo is decoded at 1/2, 1/4 or 1/8 size until its long side is at most this (JPEG decodes
    reduced sizes at a fraction of the cost); the mask is grown there and scaled back."""


@dataclass(frozen=True)
class PointEvidence:
    """The points of one photo that land on a rendered element."""

    occluder_px: npt.NDArray[np.int64]
    """(k, 2) pixel (column, row) of points in front of the rendered surface."""
    surface_px: npt.NDArray[np.int64]
    """(m, 2) pixel (column, row) of points on the rendered surface."""
    surface_element: npt.NDArray[np.int64]
    """(m,) the element rendered at each surface point's pixel."""


def point_evidence(camera: Camera, cam_from_world: npt.ArrayLike, points_world: npt.ArrayLike,
                   element_index: npt.NDArray[np.int32], depth_m: npt.NDArray[np.float32],
                   settings: OcclusionSettings = OcclusionSettings(),
                   seen: npt.NDArray[np.bool_] | None = None) -> PointEvidence:
    """Which points lie in front of, or on, the rendered surface at their pixel.

    The point's camera-frame z is compared with the nearest rendered depth in the 3 x 3 pixels around its
    pixel (in front: nearer than it by the margin) and with the depth of its own pixel (on: within the
    margin). Any point in front counts; a point on the surface counts only where the photo observes it
    (``seen``: (n,) bool, None: unknown, every point), since a point that other photos see on the surface
    may lie behind an occluder in this one. Points behind the surface are not used.
    """
    pose = np.asarray(cam_from_world, np.float64)
    points_cam = np.asarray(points_world, np.float64).reshape(-1, 3) @ pose[:3, :3].T + pose[:3, 3]
    seen_here = np.ones(len(points_cam), bool) if seen is None else np.asarray(seen, bool)
    height, width = element_index.shape
    pixels = img_from_cam(camera, points_cam)
    inside = np.isfinite(pixels).all(axis=1)
    inside[inside] = (pixels[inside, 0] >= 0) & (pixels[inside, 0] < width) & (pixels[inside, 1] >= 0) \
        & (pixels[inside, 1] < height)
    cols, rows = pixels[inside, 0].astype(np.int64), pixels[inside, 1].astype(np.int64)
    z, seen_here = points_cam[inside, 2], seen_here[inside]
    element = element_index[rows, cols].astype(np.int64)
    depth = depth_m[rows, cols].astype(np.float64)
    nearest = depth.copy()
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r, c = np.clip(rows + dr, 0, height - 1), np.clip(cols + dc, 0, width - 1)
            nearest = np.minimum(nearest, depth_m[r, c])
    on_bim = element >= 0
    margin = settings.margin_m + settings.margin_fraction * depth
    with np.errstate(invalid="ignore"):  # inf - inf where a neighbour pixel shows no element
        front = on_bim & (z < nearest - settings.margin_m - settings.margin_fraction * nearest)
    on = on_bim & ~front & seen_here & (np.abs(z - depth) <= margin)
    xy = np.column_stack([cols, rows])
    return PointEvidence(xy[front], xy[on], element[on])


def occluder_mask(image_bgr: npt.NDArray[np.uint8], factor: int, element_index: npt.NDArray[np.int32],
                  evidence: PointEvidence, settings: OcclusionSettings = OcclusionSettings()
                  ) -> npt.NDArray[np.bool_]:
    """(h, w) bool at full size: element pixels an occluder hides.

    image_bgr: the photo decoded at 1/factor of its size (files.image_header.read_photo(reduced=factor):
    JPEG rounds the size up, PNG down); its pixel (i, j) covers the full-size pixels (i f.., j f..).
    """
    import cv2

    height, width = element_index.shape
    if not len(evidence.occluder_px):
        return np.zeros((height, width), bool)
    small_h, small_w = image_bgr.shape[:2]
    check_reduced(image_bgr.shape, width, height, factor)
    rows, cols = sampled_pixels(height, small_h, factor), sampled_pixels(width, small_w, factor)
    on_element = element_index[np.ix_(rows, cols)] >= 0
    seeds = np.minimum(evidence.occluder_px // factor, [small_w - 1, small_h - 1])
    surface = np.minimum(evidence.surface_px // factor, [small_w - 1, small_h - 1])
    not_seed = np.ones((small_h, small_w), np.uint8)
    not_seed[seeds[:, 1], seeds[:, 0]] = 0
    far = cv2.distanceTransform(not_seed, cv2.DIST_L2, 3) > settings.reach * float(np.hypot(small_w, small_h))
    markers = np.zeros((small_h, small_w), np.int32)
    markers[on_element & far] = SURFACE
    markers[surface[:, 1], surface[:, 0]] = SURFACE
    markers[seeds[:, 1], seeds[:, 0]] = OCCLUDER
    cv2.watershed(np.ascontiguousarray(image_bgr), markers)
    hidden = (markers == OCCLUDER) & ~far
    return to_full_size(hidden, width, height, factor) & (element_index >= 0)


def label_scores(evidence: PointEvidence, element_index: npt.NDArray[np.int32], elements) -> dict[int, float | None]:
    """Per element: the share of the points on its labelled pixels that confirm the BIM surface (the rest
    lie in front of it, where the mask did not reach); None where none of its pixels has a point."""
    confirmed = np.bincount(evidence.surface_element[element_index[evidence.surface_px[:, 1],
                                                                   evidence.surface_px[:, 0]] >= 0],
                            minlength=int(element_index.max()) + 1 if element_index.size else 0)
    front_at = element_index[evidence.occluder_px[:, 1], evidence.occluder_px[:, 0]]
    unmasked = np.bincount(front_at[front_at >= 0], minlength=len(confirmed))
    scores: dict[int, float | None] = {}
    for e in elements:
        seen = int(confirmed[e] + unmasked[e]) if e < len(confirmed) else 0
        scores[int(e)] = round(float(confirmed[e]) / seen, 4) if seen else None
    return scores
