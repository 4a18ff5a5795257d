"""Faces binned by band of tile rows, so that a kernel's band visits only the faces that reach its rows.

The numba kernels split a canvas's tile rows into bands (band b holds tile rows [b tiles_h // bands,
(b + 1) tiles_h // bands)) and draw the bands in parallel, each writing its own rows only. A band that
looped over every face would cost bands x faces steps however few pixels a face covers (most faces of a
detailed model cover one band or two); binned, a face is visited by the bands its tiles meet alone, in
the order given (nearest first for the z-buffer, element after element for silhouettes).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def band_rows(band, tiles_h, bands):
    """Tile rows [tr0, tr1) of `band`."""
    return band * tiles_h // bands, (band + 1) * tiles_h // bands


@numba.njit(cache=True, inline="always")
def band_of_row(ti, tiles_h, bands):
    """The band holding tile row ti: the largest b with b tiles_h // bands <= ti (bands <= tiles_h)."""
    return ((ti + 1) * bands - 1) // tiles_h


@numba.njit(cache=True, nogil=True)
def bin_faces(order, tile_ranges, tiles_h, bands):
    """The faces of each band: band b's are faces[start[b]:start[b + 1]], in the order of `order`, those
    whose tile rows [tile_ranges[f, 0], tile_ranges[f, 1]) meet the band's (faces that meet no tile are
    left out). order: (n,) int64 face numbers; tile_ranges: (m, 4) int64 (numba_zbuffer._tile_ranges);
    1 <= bands <= tiles_h. Returns start (bands + 1,) int64 and faces int64."""
    start = np.zeros(bands + 1, np.int64)
    for o in range(order.shape[0]):
        f = order[o]
        if tile_ranges[f, 0] < tile_ranges[f, 1]:
            for b in range(band_of_row(tile_ranges[f, 0], tiles_h, bands),
                           band_of_row(tile_ranges[f, 1] - 1, tiles_h, bands) + 1):
                start[b + 1] += 1
    for b in range(bands):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    faces = np.empty(start[bands], np.int64)
    for o in range(order.shape[0]):
        f = order[o]
        if tile_ranges[f, 0] < tile_ranges[f, 1]:
            for b in range(band_of_row(tile_ranges[f, 0], tiles_h, bands),
                           band_of_row(tile_ranges[f, 1] - 1, tiles_h, bands) + 1):
                faces[fill[b]] = f
                fill[b] += 1
    return start, faces
