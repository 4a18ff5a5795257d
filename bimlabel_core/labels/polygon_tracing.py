"""Masks as polygons that OpenCV fills back to the same pixels (the YOLO export, COCO's polygon option).

Trainers built on OpenCV (ultralytics, supervision) turn a polygon into a mask with ``cv2.fillPoly``
on integer pixel coordinates, which fills every pixel the outline passes through. So the outline runs
through the centres of the part's boundary pixels (OpenCV's convention: the pixel of column x, row y is
the point (x, y)), and not around their corners, which comes out a pixel too big.

Each vertex is written a quarter pixel past its pixel's index, (x + 0.25, y + 0.25): truncating it
(``astype(int)``, ultralytics and supervision) and rounding it (``np.round``) both give the pixel back,
even after the vertex went through normalised float32 coordinates (YOLO) of an image of 10,000 pixels.

An 8-connected part is one outline. Its holes are bridged into it the way ultralytics' own converter
joins segments (``merge_multi_segment``): a cut from the outline's vertex nearest to the hole, once around
the hole, and back along the cut, so that one polygon holds the part and fillPoly leaves the hole empty
(the cut's own pixels aside). Parts are ordered top-most first, so the output is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from bimlabel_core.labels.element_labels import ElementLabel, RleDict, mask_box

CENTRE_OFFSET_PX = 0.25
"""Added to a boundary pixel's index to make its vertex: int() and round() both give the index back."""


@dataclass(frozen=True)
class Part:
    """One 8-connected part of a mask: its outline and its holes, (k, 2) int32 pixel indices (x, y) of
    boundary pixels in image coordinates, in the order OpenCV traced them."""

    outline: npt.NDArray[np.int32]
    holes: tuple[npt.NDArray[np.int32], ...]


def traced_parts(label_or_mask: ElementLabel | RleDict | npt.NDArray[np.bool_]) -> list[Part]:
    """The parts of the mask (a label, an RLE or an (h, w) mask), top-most first, then left-most."""
    crop, x0, y0 = mask_box(label_or_mask)
    if crop.size == 0:
        return []
    padded = np.pad(crop, 1)  # findContours reads the image border as background only with a margin
    contours, hierarchy = cv2.findContours(padded, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    offset = np.array([x0 - 1, y0 - 1], np.int32)
    holes: dict[int, list[npt.NDArray[np.int32]]] = {}
    outlines = []
    for k, contour in enumerate(contours):
        points = contour.reshape(-1, 2).astype(np.int32) + offset
        parent = int(hierarchy[0, k, 3])
        if parent < 0:
            outlines.append((k, points))
        else:
            holes.setdefault(parent, []).append(points)
    parts = [Part(points, tuple(sorted(holes.get(k, []), key=_top_left))) for k, points in outlines]
    return sorted(parts, key=lambda p: _top_left(p.outline))


def _top_left(points: npt.NDArray[np.int32]) -> tuple[int, int, int]:
    """Sort key: the top-most, then left-most vertex, then the vertex count (ties of touching parts)."""
    y = int(points[:, 1].min())
    return y, int(points[points[:, 1] == y, 0].min()), len(points)


def bridged(part: Part) -> npt.NDArray[np.int32]:
    """(k, 2) int32: the part's outline with each hole joined in by a cut from the nearest vertex; at
    least 3 vertices (a part of one or two vertices, a dot or a straight line, is repeated to 3)."""
    polygon = part.outline
    for hole in part.holes:
        d2 = ((polygon[:, None, :].astype(np.int64) - hole[None, :, :]) ** 2).sum(axis=2)
        i, j = np.unravel_index(int(np.argmin(d2)), d2.shape)
        around = np.concatenate([hole[j:], hole[:j + 1]])
        polygon = np.concatenate([polygon[:i + 1], around, polygon[i:]])
    if len(polygon) < 3:
        polygon = np.resize(polygon, (3, 2))
    return polygon


def centre_polygons(label_or_mask: ElementLabel | RleDict | npt.NDArray[np.bool_]) -> list[npt.NDArray[np.float64]]:
    """Per part one polygon, (k, 2) float64 pixel coordinates (x, y) in OpenCV's convention plus
    :data:`CENTRE_OFFSET_PX`, holes bridged: ``cv2.fillPoly`` of them, truncated or rounded to int,
    gives back the mask (up to the pixels of the cuts into holes)."""
    return [bridged(part) + CENTRE_OFFSET_PX for part in traced_parts(label_or_mask)]


def coco_polygons(label_or_mask: ElementLabel | RleDict | npt.NDArray[np.bool_]) -> list[list[float]] | None:
    """COCO polygons ([[x1, y1, x2, y2, ...], ...], a union of parts) in the pixel-centre convention of
    :func:`centre_polygons`; None when a part has a hole, which a COCO polygon list cannot leave out
    (the caller keeps the RLE), and [] for an empty mask."""
    parts = traced_parts(label_or_mask)
    if any(part.holes for part in parts):
        return None
    return [[float(v) for v in (bridged(part) + CENTRE_OFFSET_PX).reshape(-1)] for part in parts]


def yolo_segment_lines(class_index: int, label_or_mask: ElementLabel | RleDict | npt.NDArray[np.bool_],
                       width_px: int, height_px: int) -> list[str]:
    """Ultralytics segment lines (``class x1 y1 x2 y2 ...``, coordinates divided by the image's width and
    height, 6 decimals), one per part of the mask."""
    if width_px <= 0 or height_px <= 0:
        raise ValueError(f"image size must be positive, got {width_px} x {height_px}")
    scale = np.array([1.0 / width_px, 1.0 / height_px])
    lines = []
    for polygon in centre_polygons(label_or_mask):
        values = (polygon * scale).reshape(-1)
        lines.append(f"{int(class_index)} " + " ".join(f"{v:.6f}" for v in values))
    return lines
