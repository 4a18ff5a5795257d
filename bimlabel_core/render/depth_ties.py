"""Which surfaces along a ray are a tie: copies of one element in two files, and coincident surfaces.

Surfaces of distinct elements are ordered by their exact depth, however thin the layer between them (a
1 mm plate on a wall is seen in front of the wall). Two kinds of surfaces tie, and a tie goes to the
element of best (lowest) priority (base.file_priority: the preferred or earlier file):
- copies: elements of different source files whose bounding boxes overlap by an IoU of at least
  COPY_BOX_IOU, as when two trades model the same window frame. Their surfaces tie when they lie within
  the tie tolerance ([render] tie_tolerance_m) of each other.
- coincident surfaces of any two elements: within the floating-point noise of the coordinates
  (`coordinate_noise_m`) of each other, as where a wall's end face is flush with a column's face.

Both distances are between surfaces, along their normal; along a ray they grow as the ray grazes the
surface (window_along_ray_m: distance * z / h, h the distance of the surface's plane from the camera
centre), up to WINDOW_CAP tie tolerances (window_cap_m). Every backend applies the rule the same way at a pixel whose
nearest hit is face f0 of element e0 at depth z0: an element e hit at depth z is a candidate when e is a
copy of e0 (same copy group) and z <= z0 + window_along_ray_m(z0, f0, tie_tolerance_m), or when
z <= z0 + window_along_ray_m(z0, f0, coordinate noise); the candidate of best priority wins, then the
nearest.
"""

from __future__ import annotations

import functools

import numpy as np
import numpy.typing as npt

NOISE_ULPS = 8.0
"""Coincident surfaces lie within this many float32 rounding steps (2^-24 relative) of the largest
coordinate: each stored vertex is rounded by at most half a step per axis, a point of a triangle by at
most the worst of its vertices, and two surfaces each carry their own rounding (with a margin)."""
NOISE_FLOOR_M = 1e-9
"""The smallest coordinate noise, metres (a model around the origin)."""
WINDOW_CAP = 8.0
"""The tie window along a ray is at most this many tie tolerances, or coordinate noises where that is
more (reached where the ray meets the surface at 83 degrees from its normal), so that a renderer can
skip what lies farther behind."""
COPY_BOX_IOU = 0.5
"""Elements of two files whose bounding boxes overlap at least this much (intersection over union) are
copies of one element: Schependomlaan's window frames, IfcMember OUTER_FRAME in one trade's file and
IfcWindow in another's, overlap by 0.80 to 0.83; a 1 mm plate on a 250 mm wall by 0.004."""


def coordinate_noise_m(vertices_m: npt.NDArray[np.floating]) -> float:
    """How far apart (metres, along the surface normal) two coincident surfaces may lie after the
    vertices were stored as float32 world coordinates: NOISE_ULPS rounding steps of the largest
    |coordinate|."""
    if not len(vertices_m):
        return NOISE_FLOOR_M
    largest = float(np.abs(np.asarray(vertices_m, np.float64)).max())
    return max(NOISE_FLOOR_M, NOISE_ULPS * largest * 2.0**-24)


def window_cap_m(tie_tolerance_m: float, noise_m: float) -> float:
    """The widest tie window along a ray, metres: WINDOW_CAP times the larger of the two distances
    (so that coincident surfaces still tie with a tie tolerance of 0)."""
    return WINDOW_CAP * max(tie_tolerance_m, noise_m)


def window_along_ray_m(z_m: npt.ArrayLike, inverse_distance: npt.ArrayLike, distance_m: float,
                       cap_m: float) -> npt.NDArray[np.float64]:
    """The depth window [m] along a ray within which a surface at depth z_m, on a face with
    inverse distance `inverse_distance` (1 / h, h its plane's distance from the camera centre, per metre),
    lies within distance_m of another parallel one:
    distance_m * z / h, at most cap_m (window_cap_m)."""
    with np.errstate(invalid="ignore"):
        window = distance_m * np.asarray(z_m, np.float64) * np.asarray(inverse_distance, np.float64)
    return np.minimum(np.nan_to_num(window, nan=cap_m, posinf=cap_m), cap_m)


def element_boxes(vertices_m: npt.NDArray[np.floating], faces: npt.NDArray[np.integer],
                  face_element: npt.NDArray[np.integer], n_elements: int) -> npt.NDArray[np.float64]:
    """(n_elements, 6) bounding box (xmin, ymin, zmin, xmax, ymax, zmax) of each element's faces,
    metres; NaN for an element without faces."""
    boxes = np.full((n_elements, 6), np.nan)
    if not len(faces):
        return boxes
    corners = np.asarray(vertices_m, np.float64)[faces.reshape(-1)].reshape(-1, 3, 3)
    lo, hi = np.full((n_elements, 3), np.inf), np.full((n_elements, 3), -np.inf)
    np.minimum.at(lo, face_element, corners.min(axis=1))
    np.maximum.at(hi, face_element, corners.max(axis=1))
    present = np.isfinite(lo[:, 0])
    boxes[present] = np.concatenate([lo, hi], axis=1)[present]
    return boxes


def copy_groups(boxes: npt.NDArray[np.float64], source_file: npt.NDArray[np.integer],
                tolerance_m: float) -> npt.NDArray[np.int32]:
    """(n,) int32 copy group per element: the lowest element index among the elements it is linked to,
    two elements being linked when they come from different source files and their boxes
    (element_boxes, every side at least tolerance_m long) overlap by an IoU of COPY_BOX_IOU or more.
    An element without copies is its own group."""
    n = len(boxes)
    parent = np.arange(n)
    present = np.flatnonzero(np.isfinite(boxes[:, 0]))
    if len(present) < 2 or not tolerance_m > 0:
        return parent.astype(np.int32)
    lo = boxes[present, :3]
    hi = np.maximum(boxes[present, 3:], lo + tolerance_m)
    order = np.argsort(lo[:, 0], kind="stable")
    pairs = _overlapping_pairs_kernel()(lo[order], hi[order], np.asarray(source_file)[present][order].astype(np.int64),
                               COPY_BOX_IOU)
    for a, b in present[order][pairs].tolist():
        ra, rb = _root(parent, a), _root(parent, b)
        parent[max(ra, rb)] = min(ra, rb)
    return np.array([_root(parent, e) for e in range(n)], np.int32)


@functools.cache
def _overlapping_pairs_kernel():
    """The kernel of copy_groups, made on first use: importing this module (as render.base does, for
    every run, a rerun that renders nothing included) does not import numba."""
    import numba

    @numba.njit(cache=True)
    def overlapping_pairs(lo, hi, source, min_iou):
        """(k, 2) int64 pairs (i, j) of boxes sorted by lo[:, 0] from different sources whose IoU >=
        min_iou. An IoU is at most the IoU of the boxes' extents along x, so box j can be linked to an
        earlier box i only while lo[j, 0] - lo[i, 0] <= (1 - min_iou) * (hi[i, 0] - lo[i, 0])."""
        n = lo.shape[0]
        out = np.empty((max(n, 16), 2), np.int64)
        k = 0
        for i in range(n):
            reach = lo[i, 0] + (1.0 - min_iou) * (hi[i, 0] - lo[i, 0])
            vi = (hi[i, 0] - lo[i, 0]) * (hi[i, 1] - lo[i, 1]) * (hi[i, 2] - lo[i, 2])
            for j in range(i + 1, n):
                if lo[j, 0] > reach:
                    break
                if source[j] == source[i]:
                    continue
                inter = 1.0
                for a in range(3):
                    inter *= max(0.0, min(hi[i, a], hi[j, a]) - max(lo[i, a], lo[j, a]))
                vj = (hi[j, 0] - lo[j, 0]) * (hi[j, 1] - lo[j, 1]) * (hi[j, 2] - lo[j, 2])
                if inter >= min_iou * (vi + vj - inter):
                    if k == out.shape[0]:
                        grown = np.empty((2 * k, 2), np.int64)
                        grown[:k] = out
                        out = grown
                    out[k, 0], out[k, 1] = i, j
                    k += 1
        return out[:k]

    return overlapping_pairs


def _root(parent: np.ndarray, e: int) -> int:
    while parent[e] != e:
        parent[e] = parent[parent[e]]
        e = parent[e]
    return int(e)
