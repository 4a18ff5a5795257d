"""From rasterised texels to pixels: every pixel's element and depth along its own ray.

A tile of the `opengl` backend holds four face buffers (gl_programs): the nearest face of every texel
(pass A), the face that wins it under the tie rule (pass B), the edges of thin faces in front (pass C)
and an element that may take the tie a texel away (near ties). A pixel samples the tile along its true
ray (gl_layout has the coordinates). Where the texels of its window (the 2 x 2 around the ray; the
pixel's own texel when every pixel ray is a texel centre) show one element in passes A and B and no
other element in C or the near ties, and a face of that element seen around the ray contains it, that
is the answer, with the depth on the pixel's ray. Elsewhere (element edges, faces thinner than a texel,
which a pinhole raster may not sample at all, ties that turn) the pixel is resolved exactly against
every face of every element seen in the four buffers one texel around the window, with the reference
backend's tie rule: the best priority among the elements hit within tie_m of the nearest hit, then the
nearest. Only an element that shows in none of those texels can be missed.

The ray-face test is the numba backend's (numba_zbuffer._setup_triangles once per photo, cone_depth): the ray
(x, y, 1) is inside a face when its three edge functions are >= 0, the camera-frame depth is
z = det / (their sum), and hits nearer than `near` do not count. Faces are also boxed in blocks of
BLOCK consecutive faces, so a pixel skips most of a large element's faces at once.
"""

from __future__ import annotations

import numba
import numpy as np

from bimlabel_core.render.numba_zbuffer import cone_depth

BLOCK = 8
"""Consecutive faces per block box."""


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
def _nearest_hit(tri, bbox, blocks, first, end, x, y, near):
    """Nearest hit depth [m] of the ray (x, y, 1) on the faces [first, end) (inf: none)."""
    nearest = np.inf
    for b in range(first // BLOCK, -(-end // BLOCK)):
        if _in_box(blocks, b, x, y):
            for f in range(max(first, b * BLOCK), min(end, (b + 1) * BLOCK)):
                nearest = min(nearest, _hit(tri, bbox, f, x, y, near))
    return nearest


@numba.njit(cache=True)
def _resolve_exactly(x, y, face_a, face_b, face_c, face_d, jlo, jhi, ilo, ihi, tri, bbox, blocks, el_first, el_end,
                     face_element, priority, tie_m, near, seen, seen_z):
    """(element, z) of the ray (x, y, 1) among all faces of the elements seen in the texels
    [jlo, jhi) x [ilo, ihi) of the four buffers: the best priority among the elements whose nearest hit
    is within tie_m of the nearest of all, then the nearest. seen, seen_z: scratch (>= 4 * texels)."""
    n_seen = 0
    for jj in range(jlo, jhi):
        for ii in range(ilo, ihi):
            for f in (face_a[jj, ii], face_b[jj, ii], face_c[jj, ii], face_d[jj, ii]):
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
    nearest = np.inf
    winner, winner_z = -1, np.inf
    for k in range(n_seen):  # each element's nearest hit
        e = seen[k]
        seen_z[k] = _nearest_hit(tri, bbox, blocks, el_first[e], el_end[e], x, y, near)
        nearest = min(nearest, seen_z[k])
    if nearest == np.inf:
        return winner, winner_z
    for k in range(n_seen):
        e, z = seen[k], seen_z[k]
        if z <= nearest + tie_m and (winner < 0 or priority[e] < priority[winner] or (
                priority[e] == priority[winner] and z < winner_z)):
            winner, winner_z = e, z
    return winner, winner_z


@numba.njit(cache=True, inline="always")
def _window_element(face_a, face_b, face_c, face_d, face_element, j0, i0, span):
    """The element e (-1: none) that every texel of the window [j0, j0 + span) x [i0, i0 + span) shows in
    passes A and B, with no other element's face in pass C or among the near ties; -2: mixed."""
    e = _element(face_b[j0, i0], face_element)
    for jj in range(j0, j0 + span):
        for ii in range(i0, i0 + span):
            if _element(face_b[jj, ii], face_element) != e or _element(face_a[jj, ii], face_element) != e:
                return -2
            c, d = _element(face_c[jj, ii], face_element), _element(face_d[jj, ii], face_element)
            if (c >= 0 and c != e) or (d >= 0 and d != e):
                return -2
    return e


@numba.njit(cache=True, parallel=True)
def resolve_tile(pixels, rays, rot, fx, fy, cx, cy, aligned, face_a, face_b, face_c, face_d, tri, bbox, blocks,
                 el_first, el_end, face_element, priority, tie_m, near, index, depth):
    """Write index[p] (element, int32) and depth[p] (camera z, float32) for the flat pixel indices p in
    `pixels` from the tile's face buffers face_a, face_b, face_c, face_d (height, width) int32 (negative:
    none; see opengl._draw_tile).

    rays (n, 2) float32 are the pixels' normalised rays (x/z, y/z); rot (3, 3) is the tile's
    view_from_cam and fx, fy, cx, cy its texel grid (gl_layout.Tile); aligned: every pixel ray is a
    texel centre (an undistorted camera), so the pixel's own texel decides where it is not mixed, else
    the 2 x 2 texels around the ray do. tri, bbox are the faces' edge functions and boxes in this
    photo's camera frame, blocks their block boxes; el_first, el_end each element's faces. Returns how
    many pixels were resolved exactly.
    """
    th, tw = face_b.shape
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
            e = _window_element(face_a, face_b, face_c, face_d, face_element, j0, i0, span)
            if e == -1:
                continue
            if e >= 0:
                z = _window_hit(tri, bbox, face_b, face_c, face_element, e, j0, i0, span, x, y, near)
                if z < np.inf:
                    index[p], depth[p] = e, z
                    continue
            exact[chunk] += 1
            winner, z = _resolve_exactly(x, y, face_a, face_b, face_c, face_d, max(j0 - 1, 0),
                                         min(j0 + span + 1, th), max(i0 - 1, 0), min(i0 + span + 1, tw), tri, bbox,
                                         blocks, el_first, el_end, face_element, priority, tie_m, near, seen, seen_z)
            if winner >= 0:
                index[p], depth[p] = winner, z
    return exact.sum()


@numba.njit(cache=True, inline="always")
def _window_hit(tri, bbox, face_b, face_c, face_element, e, j0, i0, span, x, y, near):
    """Nearest depth at which a face of element e seen near the ray (passes B and C, one texel around the
    window) contains the ray; inf when none does."""
    z, tested = np.inf, -1
    th, tw = face_b.shape
    for jj in range(max(j0 - 1, 0), min(j0 + span + 1, th)):
        for ii in range(max(i0 - 1, 0), min(i0 + span + 1, tw)):
            for f in (face_b[jj, ii], face_c[jj, ii]):
                if f >= 0 and f != tested and face_element[f] == e:  # mostly one face: test it once
                    z, tested = min(z, _hit(tri, bbox, f, x, y, near)), f
    return z
