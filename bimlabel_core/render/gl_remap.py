"""From rasterised texels to pixels: every pixel's element and depth along its own ray.

A tile of the `opengl` backend holds four face buffers (gl_programs, TileBuffers): the nearest face of
every texel (pass A), the face that wins it under the tie rule (pass B), the edges of thin faces in
front (pass C) and an element that may take the tie a texel away (near ties). A pixel samples the tile
along its true ray (gl_layout has the coordinates). Where the texels of its window (the 2 x 2 around the
ray; the pixel's own texel when every pixel ray is a texel centre) show one element in passes A and B
and no other element in C or the near ties, and a face of that element seen around the ray contains it,
that is the answer, with the depth on the pixel's ray. Elsewhere (element edges, faces thinner than a
texel, which a pinhole raster may not sample at all, ties that turn) the pixel is resolved exactly
against every face of every element seen in the four buffers one texel around the window, with the tie
rule of depth_ties (as the reference backend applies it): among the copies of the nearest hit's element
hit within tie_m of it, and the other elements hit within the coordinate noise of it (both along the
normal of the nearest hit's face), the best priority, then the nearest. Only an element that shows in
none of those texels can be missed.

The ray-face test is the numba backend's (numba_zbuffer._setup_triangles once per photo, cone_depth): the ray
(x, y, 1) is inside a face when its three edge functions are >= 0, the camera-frame depth is
z = det / (their sum), and hits nearer than `near` do not count. Faces are also boxed in blocks of
BLOCK consecutive faces, so a pixel skips most of a large element's faces at once.

resolve_tile takes its inputs as records (NamedTuples, each one argument): TileGrid, TileBuffers, RayFaces
and ElementTies.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
import numpy.typing as npt

from bimlabel_core.render.depth_ties import WINDOW_CAP
from bimlabel_core.render.numba_zbuffer import cone_depth

BLOCK = 8
"""Consecutive faces per block box."""


class TileGrid(NamedTuple):
    """Where a tile's texels lie (gl_layout.Tile): texel (i, j) has its centre at window (i + 0.5, j + 0.5),
    the window coordinates of a view point (X, Y, Z) being (fx X/Z + cx, fy Y/Z + cy)."""

    view_from_cam: npt.NDArray[np.float64]
    """(3, 3) float64 rotation from the camera frame to the tile's view (gl_layout.VIEW_FROM_CAM)."""
    fx: float
    """Texels per unit of the view's X/Z."""
    fy: float
    """Texels per unit of the view's Y/Z."""
    cx: float
    """Window x of the view's axis, texels."""
    cy: float
    """Window y of the view's axis, texels."""
    aligned: bool
    """Every pixel ray is a texel centre (an undistorted camera): the pixel's own texel decides where it
    is not mixed, else the 2 x 2 texels around the ray do."""


class TileBuffers(NamedTuple):
    """The face buffers of one drawn tile (opengl._draw_tile): (height, width) int32 face per texel,
    negative where none."""

    nearest: npt.NDArray[np.int32]
    """Pass A: the nearest face."""
    ties: npt.NDArray[np.int32]
    """Pass B: the face that wins under the tie rule."""
    edges: npt.NDArray[np.int32]
    """Pass C: an edge of a thin face in front of pass A's surface."""
    near_ties: npt.NDArray[np.int32]
    """A face of the element that may take the tie a texel away."""


class RayFaces(NamedTuple):
    """The photo's faces as the ray test reads them, in its camera frame."""

    tri: npt.NDArray[np.float64]
    """(m, 12) float64 edge functions, det, nearest z and 1/h per face (numba_zbuffer._setup_triangles)."""
    bbox: npt.NDArray[np.float64]
    """(m, 4) float64 normalised-plane box (xmin, xmax, ymin, ymax) of each face's part in front."""
    blocks: npt.NDArray[np.float64]
    """(ceil(m / BLOCK), 4) float64 union of the boxes of each block of BLOCK faces (block_boxes)."""


class ElementTies(NamedTuple):
    """Each element's faces, and the tie rule between elements (depth_ties)."""

    first_face: npt.NDArray[np.int64]
    """(n_elements,) int64 first face of each element."""
    end_face: npt.NDArray[np.int64]
    """(n_elements,) int64 end (exclusive) of each element's faces."""
    face_element: npt.NDArray[np.int32]
    """(m,) int32 element of every face."""
    priority: npt.NDArray[np.int32]
    """(n_elements,) int32 tie rank per element, lower wins."""
    group: npt.NDArray[np.int32]
    """(n_elements,) int32 copy group per element (depth_ties.copy_groups)."""
    tie_m: float
    """Tie tolerance between copies, metres of camera z."""
    noise_m: float
    """Coordinate noise, metres (depth_ties.coordinate_noise_m): the tie distance of other surfaces."""
    near: float
    """Nearest camera z drawn, metres."""


@numba.njit(cache=True, parallel=True)
def block_boxes(bbox):
    """(ceil(m / BLOCK), 4) union of the normalised-plane boxes (xmin, xmax, ymin, ymax) of each block."""
    m = bbox.shape[0]
    n = -(-m // BLOCK)
    out = np.empty((n, 4))
    for b in numba.prange(n):
        x0, x1, y0, y1 = np.inf, -np.inf, np.inf, -np.inf
        for f in range(b * BLOCK, min((b + 1) * BLOCK, m)):
            x0, x1 = min(x0, bbox[f, 0]), max(x1, bbox[f, 1])
            y0, y1 = min(y0, bbox[f, 2]), max(y1, bbox[f, 3])
        out[b, 0], out[b, 1], out[b, 2], out[b, 3] = x0, x1, y0, y1
    return out


@numba.njit(cache=True, parallel=True)
def faces_of_keys(buffer, key_face, key_top):
    """In place: the near-tie buffer's key_top - key values (negative: none) to a face of that element."""
    for j in numba.prange(buffer.shape[0]):
        for i in range(buffer.shape[1]):
            v = buffer[j, i]
            buffer[j, i] = key_face[key_top - v] if 0 <= key_top - v < key_face.shape[0] and v >= 0 else -1


@numba.njit(cache=True, inline="always")
def _in_box(box, k, x, y):
    return box[k, 0] <= x <= box[k, 1] and box[k, 2] <= y <= box[k, 3]


@numba.njit(cache=True, inline="always")
def _hit(tri, bbox, f, x, y, near):
    """Camera z [m] where the ray (x, y, 1) meets face f, inf when it misses."""
    if f < 0 or not _in_box(bbox, f, x, y):
        return np.inf
    return cone_depth(tri[f], x, y, near)


@numba.njit(cache=True, inline="always")
def _element(face, face_element):
    return face_element[face] if face >= 0 else -1


@numba.njit(cache=True)
def _nearest_hit(faces, first, end, x, y, near):
    """(depth [m], face) of the nearest hit of the ray (x, y, 1) on the RayFaces [first, end) (inf, -1:
    none)."""
    tri, bbox, blocks = faces
    nearest, nearest_face = np.inf, -1
    for b in range(first // BLOCK, -(-end // BLOCK)):
        if _in_box(blocks, b, x, y):
            for f in range(max(first, b * BLOCK), min(end, (b + 1) * BLOCK)):
                z = _hit(tri, bbox, f, x, y, near)
                if z < nearest:
                    nearest, nearest_face = z, f
    return nearest, nearest_face


@numba.njit(cache=True)
def _resolve_exactly(x, y, buffers, window, faces, elements, seen, seen_z):
    """(element, z) of the ray (x, y, 1) among all faces of the elements seen in the texels
    window = (jlo, jhi, ilo, ihi), [jlo, jhi) x [ilo, ihi), of the four TileBuffers, by depth_ties' rule:
    with z0 the nearest hit of all, on face f0 of element e0, the best priority among the elements whose
    nearest hit is within z0 + min(cap, distance * z0 / h0) (depth_ties.window_along_ray_m, h0 the
    distance of f0's plane from the camera centre), the distance being tie_m for the copies of e0 (one copy
    group) and noise_m for the others; then the nearest. seen, seen_z: scratch (>= 4 * texels)."""
    jlo, jhi, ilo, ihi = window
    nearest, ties, edges, near_ties = buffers
    first_face, end_face, face_element, priority, group, tie_m, noise_m, near = elements
    n_seen = 0
    for jj in range(jlo, jhi):
        for ii in range(ilo, ihi):
            for f in (nearest[jj, ii], ties[jj, ii], edges[jj, ii], near_ties[jj, ii]):
                e = _element(f, face_element)
                if e < 0:
                    continue
                new = True
                for k in range(n_seen):
                    if seen[k] == e:
                        new = False
                        break
                if new:
                    seen[n_seen] = e
                    n_seen += 1
    nearest, nearest_face = np.inf, -1
    winner, winner_z = -1, np.inf
    for k in range(n_seen):  # each element's nearest hit
        e = seen[k]
        seen_z[k], f = _nearest_hit(faces, first_face[e], end_face[e], x, y, near)
        if seen_z[k] < nearest:
            nearest, nearest_face = seen_z[k], f
    if nearest == np.inf:
        return winner, winner_z
    nearest_group = group[face_element[nearest_face]]
    cap = WINDOW_CAP * max(tie_m, noise_m)  # depth_ties.window_cap_m
    along_ray = nearest * faces.tri[nearest_face, 11]  # z0 / h0
    for k in range(n_seen):
        e, z = seen[k], seen_z[k]
        window = (tie_m if group[e] == nearest_group else noise_m) * along_ray
        window = window if window < cap else cap  # inf and NaN too
        if z <= nearest + window and (winner < 0 or priority[e] < priority[winner] or (
                priority[e] == priority[winner] and z < winner_z)):
            winner, winner_z = e, z
    return winner, winner_z


@numba.njit(cache=True, inline="always")
def _window_element(nearest, ties, edges, near_ties, face_element, j0, i0, span):
    """The element e (-1: none) that every texel of the window [j0, j0 + span) x [i0, i0 + span) shows in
    passes A and B, with no other element's face in pass C or among the near ties; -2: mixed."""
    e = _element(ties[j0, i0], face_element)
    for jj in range(j0, j0 + span):
        for ii in range(i0, i0 + span):
            if _element(ties[jj, ii], face_element) != e or _element(nearest[jj, ii], face_element) != e:
                return -2
            c, d = _element(edges[jj, ii], face_element), _element(near_ties[jj, ii], face_element)
            if (c >= 0 and c != e) or (d >= 0 and d != e):
                return -2
    return e


@numba.njit(cache=True, inline="always")
def _window_hit(tri, bbox, ties, edges, face_element, e, j0, i0, span, x, y, near):
    """Nearest depth at which a face of element e seen near the ray (passes B and C, one texel around the
    window) contains the ray; inf when none does."""
    z, tested = np.inf, -1
    th, tw = ties.shape
    for jj in range(max(j0 - 1, 0), min(j0 + span + 1, th)):
        for ii in range(max(i0 - 1, 0), min(i0 + span + 1, tw)):
            for f in (ties[jj, ii], edges[jj, ii]):
                if f >= 0 and f != tested and face_element[f] == e:  # mostly one face: test it once
                    z, tested = min(z, _hit(tri, bbox, f, x, y, near)), f
    return z


@numba.njit(cache=True, parallel=True)
def resolve_tile(pixels, rays, grid, buffers, faces, elements, index, depth):
    """Write index[p] (element, int32) and depth[p] (camera z, float32) for the flat pixel indices p in
    `pixels` from the TileBuffers of the tile whose TileGrid is `grid`.

    rays (n, 2) float32 are the pixels' normalised rays (x/z, y/z); faces are the RayFaces of this photo,
    elements the ElementTies of the scene. Returns how many pixels were resolved exactly.
    """
    rot, fx, fy, cx, cy, aligned = grid
    nearest, ties, edges, near_ties = buffers
    tri, bbox = faces.tri, faces.bbox
    face_element, near = elements.face_element, elements.near
    th, tw = ties.shape
    span = 1 if aligned else 2
    n = pixels.shape[0]
    chunks = min(n, 256)
    exact = np.zeros(chunks, np.int64)
    for chunk in numba.prange(chunks):
        seen, seen_z = np.empty(4 * (span + 2) ** 2, np.int64), np.empty(4 * (span + 2) ** 2)
        for k in range(chunk * n // chunks, (chunk + 1) * n // chunks):
            p = pixels[k]
            x, y = np.float64(rays[p, 0]), np.float64(rays[p, 1])
            vx = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2]
            vy = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2]
            vz = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2]
            u, w = fx * vx / vz + cx - 0.5, fy * vy / vz + cy - 0.5  # texel-centre coordinates
            if aligned:
                u, w = u + 0.5, w + 0.5  # round, not floor: the pixel's own texel
            i0 = min(max(np.int64(np.floor(u)), 0), tw - span)
            j0 = min(max(np.int64(np.floor(w)), 0), th - span)
            e = _window_element(nearest, ties, edges, near_ties, face_element, j0, i0, span)
            if e == -1:
                continue
            if e >= 0:
                z = _window_hit(tri, bbox, ties, edges, face_element, e, j0, i0, span, x, y, near)
                if z < np.inf:
                    index[p], depth[p] = e, z
                    continue
            exact[chunk] += 1
            window = (max(j0 - 1, 0), min(j0 + span + 1, th), max(i0 - 1, 0), min(i0 + span + 1, tw))
            winner, z = _resolve_exactly(x, y, buffers, window, faces, elements, seen, seen_z)
            if winner >= 0:
                index[p], depth[p] = winner, z
    return exact.sum()
