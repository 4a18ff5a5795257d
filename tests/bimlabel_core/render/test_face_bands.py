"""Faces binned by band of tile rows (render.face_bands): each band gets exactly the faces whose tile rows
meet its own, in the order given."""

import numpy as np
import pytest

from bimlabel_core.render.face_bands import band_of_row, band_rows, bin_faces


@pytest.mark.parametrize("tiles_h, bands", [(456, 32), (7, 7), (10, 3), (1, 1), (33, 32)])
def test_every_tile_row_lies_in_the_band_that_holds_it(tiles_h, bands):
    for ti in range(tiles_h):
        band = band_of_row(ti, tiles_h, bands)
        tr0, tr1 = band_rows(band, tiles_h, bands)
        assert tr0 <= ti < tr1
    assert band_rows(0, tiles_h, bands)[0] == 0 and band_rows(bands - 1, tiles_h, bands)[1] == tiles_h


@pytest.mark.parametrize("tiles_h, bands", [(456, 32), (10, 3), (5, 5)])
def test_each_band_gets_the_faces_that_meet_its_rows_in_the_given_order(tiles_h, bands):
    rng = np.random.default_rng(4)
    m = 3000
    r0 = rng.integers(0, tiles_h, m)
    r1 = np.minimum(tiles_h, r0 + rng.integers(0, max(2, tiles_h // 3), m))  # some empty: r1 == r0
    ranges = np.zeros((m, 4), np.int64)
    ranges[:, 0], ranges[:, 1], ranges[:, 3] = r0, r1, 1
    order = rng.permutation(m).astype(np.int64)
    start, faces = bin_faces(order, ranges, tiles_h, bands)
    assert start[0] == 0 and start[-1] == len(faces) and (np.diff(start) >= 0).all()
    rank = np.argsort(order)
    for band in range(bands):
        tr0, tr1 = band_rows(band, tiles_h, bands)
        expected = [f for f in order if max(r0[f], tr0) < min(r1[f], tr1)]
        got = faces[start[band]:start[band + 1]]
        assert list(got) == expected
        assert (np.diff(rank[got]) > 0).all()  # the given order kept
