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

pycocotools rasterises polygons by another rule (a pixel is inside when its centre is, in coordinates
where the top-left pixel spans [0, 1] x [0, 1]), which draws these polygons half a pixel smaller and
loses parts one pixel thin; :func:`corner_polygons` traces the outline around the pixels' corners for it.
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


_PAIRS_PER_CHUNK = 1 << 22
"""Vertex pairs compared at a time when a hole looks for its nearest outline vertex (bounds the memory)."""


def bridged(part: Part) -> npt.NDArray[np.int32]:
    """(k, 2) int32: the part's outline with each hole joined in by a cut from the outline's vertex nearest
    to it, out and back along the same line; at least 3 vertices (a part of one or two vertices, a dot or
    a straight line, is repeated to 3). Each hole is bridged to the outline itself, so the cost is the
    holes' vertices times the outline's, however many holes there are."""
    outline = part.outline
    at: dict[int, list[npt.NDArray[np.int32]]] = {}
    for hole in part.holes:
        i, j = _nearest_pair(outline, hole)
        at.setdefault(i, []).append(np.concatenate([hole[j:], hole[:j + 1]]))
    if not at:
        pieces = [outline]
    else:
        pieces, start = [], 0
        for i in sorted(at):
            pieces.append(outline[start:i + 1])
            for around in at[i]:
                pieces += [around, outline[i:i + 1]]
            start = i + 1
        pieces.append(outline[start:])
    polygon = np.concatenate(pieces)
    if len(polygon) < 3:
        polygon = np.resize(polygon, (3, 2))
    return polygon


def _nearest_pair(outline: npt.NDArray[np.int32], hole: npt.NDArray[np.int32]) -> tuple[int, int]:
    """(i, j): outline[i] and hole[j] are the closest pair of vertices (the first such pair)."""
    best, best_i, best_j = None, 0, 0
    rows = max(1, _PAIRS_PER_CHUNK // max(len(hole), 1))
    hole64 = hole.astype(np.int64)
    for start in range(0, len(outline), rows):
        chunk = outline[start:start + rows].astype(np.int64)
        d2 = ((chunk[:, None, :] - hole64[None, :, :]) ** 2).sum(axis=2)
        k = int(np.argmin(d2))
        if best is None or d2.flat[k] < best:
            best = int(d2.flat[k])
            best_i, best_j = start + k // len(hole), k % len(hole)
    return best_i, best_j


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


def corner_polygons(label_or_mask: ElementLabel | RleDict | npt.NDArray[np.bool_]) -> list[list[float]] | None:
    """COCO polygons around the pixels' corners ([[x1, y1, ...], ...], COCO's continuous coordinates: the
    top-left pixel spans [0, 1] x [0, 1]), the convention pycocotools rasterises back to the same pixels
    (Detectron2, MMDetection, torchvision's references); None when a part has a hole (keep the RLE), []
    for an empty mask. Traced at twice the resolution, an outline runs through the boundary half-pixels:
    the left/top half of pixel i has index 2i, the right/bottom half 2i + 1, so (k + 1) // 2 is the corner
    on the outside of the part."""
    crop, x0, y0 = mask_box(label_or_mask)
    if crop.size == 0:
        return []
    if any(part.holes for part in traced_parts(label_or_mask)):
        return None
    fine = np.repeat(np.repeat(crop, 2, axis=0), 2, axis=1)
    contours, _ = cv2.findContours(fine, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = []
    for contour in contours:
        points = _drop_collinear(_drop_repeats((contour.reshape(-1, 2) + 1) // 2))
        out.append([float(v) for v in (points + (x0, y0)).reshape(-1)])
    out.sort(key=lambda poly: (poly[1], poly[0]))  # deterministic order: top-most part first
    return out


def _drop_repeats(points: npt.NDArray[np.int32]) -> npt.NDArray[np.int32]:
    keep = np.any(points != np.roll(points, 1, axis=0), axis=1)
    return points[keep] if keep.any() else points[:1]


def _drop_collinear(points: npt.NDArray[np.int32]) -> npt.NDArray[np.int32]:
    if len(points) < 3:
        return points
    before, after = np.roll(points, 1, axis=0), np.roll(points, -1, axis=0)
    d1, d2 = points - before, after - points
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    dot = d1[:, 0] * d2[:, 0] + d1[:, 1] * d2[:, 1]
    return points[(cross != 0) | (dot < 0)]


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
