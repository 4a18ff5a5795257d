"""Tests of bimlabel_core.labels.polygon_tracing: polygons that cv2.fillPoly fills back to the mask."""

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from bimlabel_core.labels import element_labels as lab
from bimlabel_core.labels.polygon_tracing import centre_polygons, coco_polygons, traced_parts, yolo_segment_lines


def _filled(polygons, shape, to_int) -> np.ndarray:
    """The mask OpenCV-based trainers make of polygons: each filled on its own (ultralytics, supervision)."""
    out = np.zeros(shape, np.uint8)
    for polygon in polygons:
        cv2.fillPoly(out, [to_int(np.asarray(polygon, np.float64).reshape(-1, 2)).astype(np.int32)], 1)
    return out.astype(bool)


def _random_masks(n: int, seed: int):
    """Blobs with holes, noise specks, thin lines and parts touching the image border."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        h, w = int(rng.integers(8, 160)), int(rng.integers(8, 200))
        mask = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(1, 5))):
            centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            axes = (int(rng.integers(1, 50)), int(rng.integers(1, 50)))
            cv2.ellipse(mask, centre, axes, float(rng.integers(0, 180)), 0, 360, 1, -1)
        for _ in range(int(rng.integers(0, 4))):
            cv2.circle(mask, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(1, 12)), 0, -1)
        if rng.random() < 0.3:
            cv2.line(mask, (0, int(rng.integers(0, h))), (w - 1, int(rng.integers(0, h))), 1, 1)
        if rng.random() < 0.3:
            mask |= (rng.random((h, w)) < 0.01).astype(np.uint8)
        if mask.any():
            yield mask.astype(bool)


@pytest.mark.parametrize("to_int", [np.trunc, np.round], ids=["truncated", "rounded"])
def test_opencv_fills_the_polygons_back_to_the_mask_holes_included(to_int):
    ious = []
    for mask in _random_masks(200, seed=5):
        filled = _filled(centre_polygons(mask), mask.shape, to_int)
        ious.append((filled & mask).sum() / (filled | mask).sum())
    assert min(ious) >= 0.98 and np.mean(ious) >= 0.999


def test_a_ring_two_parts_a_dot_and_a_diagonal_line_are_exact():
    mask = np.zeros((40, 60), bool)
    mask[2:20, 3:30] = True
    mask[8:12, 10:16] = False  # a window: a hole
    mask[25:35, 40:58] = True  # a second part
    mask[38, 1] = True  # one pixel
    for k in range(10):
        mask[22 + k, 5 + k] = True  # a diagonal line, one pixel wide
    parts = traced_parts(mask)
    assert [len(p.holes) for p in parts] == [1, 0, 0, 0]
    assert [int(p.outline[:, 1].min()) for p in parts] == [2, 22, 25, 38]  # top-most first
    polygons = centre_polygons(mask)
    assert all(len(p) >= 3 for p in polygons)
    for to_int in (np.trunc, np.round):
        np.testing.assert_array_equal(_filled(polygons, mask.shape, to_int), mask)


def test_vertices_lie_on_the_parts_own_pixels_not_on_their_corners():
    mask = np.zeros((10, 12), bool)
    mask[2:7, 3:9] = True
    (polygon,) = centre_polygons(mask)
    pixels = np.trunc(polygon).astype(int)
    assert mask[pixels[:, 1], pixels[:, 0]].all()
    assert pixels[:, 0].min() == 3 and pixels[:, 0].max() == 8 and pixels[:, 1].max() == 6
    # pixel-corner outlines (the old export) filled by OpenCV come out a pixel too wide and too high
    corners = np.array([[3, 2], [9, 2], [9, 7], [3, 7]])
    assert _filled([corners], mask.shape, np.trunc).sum() == 7 * 6 > mask.sum()


def test_coco_polygons_leave_a_mask_with_a_hole_to_its_rle_and_are_a_union_of_parts():
    ring = np.zeros((16, 16), bool)
    ring[2:14, 3:13] = True
    ring[6:10, 6:9] = False
    assert coco_polygons(ring) is None
    assert coco_polygons(np.zeros((4, 4), bool)) == []
    two = np.zeros((20, 30), bool)
    two[5:15, 2:12] = two[5:15, 16:28] = True
    label = lab.extract_labels(np.where(two, 1, -1).astype(np.int32))[1]
    parts = coco_polygons(label)  # from the label's RLE, as the dataset writer calls it
    assert parts == coco_polygons(two) and len(parts) == 2
    assert all(len(p) >= 6 and len(p) % 2 == 0 for p in parts)
    np.testing.assert_array_equal(_filled(parts, two.shape, np.trunc), two)
    # pycocotools reads them as the same parts, half a pixel in from the corners
    redrawn = mask_utils.decode(mask_utils.merge(mask_utils.frPyObjects(parts, 20, 30))).astype(bool)
    assert (redrawn & two).sum() / (redrawn | two).sum() > 0.8 and not (redrawn & ~two).any()


def test_yolo_lines_are_normalised_and_survive_float32_on_a_wide_photo():
    h, w = 3000, 10000
    mask = np.zeros((h, w), bool)
    mask[1234:2345, 7001:9999] = True
    mask[1500:1600, 8000:8100] = False
    mask[10:13, 9997:10000] = True  # at the right border
    lines = yolo_segment_lines(4, mask, w, h)
    assert len(lines) == 2
    polygons = []
    for line in lines:
        tokens = line.split()
        assert tokens[0] == "4" and len(tokens) >= 7 and len(tokens) % 2 == 1
        assert all(len(t.split(".")[1]) == 6 for t in tokens[1:])
        values = np.array(tokens[1:], np.float32).reshape(-1, 2)  # as ultralytics reads them
        assert ((values >= 0) & (values <= 1)).all()
        polygons.append(values * np.array([w, h], np.float32))
    for to_int in (np.trunc, np.round):
        np.testing.assert_array_equal(_filled(polygons, mask.shape, to_int), mask)
    with pytest.raises(ValueError, match="image size"):
        yolo_segment_lines(0, mask, 0, h)


def test_tracing_is_deterministic():
    masks = list(_random_masks(20, seed=9))
    first = [[p.tobytes() for p in centre_polygons(m)] for m in masks]
    assert first == [[p.tobytes() for p in centre_polygons(m)] for m in masks]


def test_corner_polygons_are_what_pycocotools_fills_back_to_the_mask_thin_parts_included():
    from bimlabel_core.labels.polygon_tracing import corner_polygons

    checked = 0
    for mask in _random_masks(150, seed=11):
        parts = corner_polygons(mask)
        if parts is None:  # a hole: the caller keeps the RLE
            assert any(p.holes for p in traced_parts(mask))
            continue
        h, w = mask.shape
        redrawn = mask_utils.decode(mask_utils.merge(mask_utils.frPyObjects(parts, h, w))).astype(bool)
        np.testing.assert_array_equal(redrawn, mask)
        checked += 1
    assert checked > 30
    line = np.zeros((5, 30), bool)
    line[2, 3:25] = True  # one pixel thin: centre polygons vanish in pycocotools, corner ones do not
    assert corner_polygons(line) == [[3.0, 2.0, 3.0, 3.0, 25.0, 3.0, 25.0, 2.0]]
    assert corner_polygons(np.zeros((3, 3), bool)) == []


def test_a_thousand_holes_bridged_into_one_polygon_fill_back_almost_exactly():
    mask = np.ones((1000, 1000), bool)
    for k in range(1000):
        y, x = divmod(k, 32)
        mask[20 + 30 * y:22 + 30 * y, 20 + 30 * x:22 + 30 * x] = False
    (polygon,) = centre_polygons(mask)
    filled = _filled([polygon], mask.shape, np.trunc)
    assert (filled & mask).sum() / (filled | mask).sum() > 0.999  # cuts cross a few other holes
    assert not (mask & ~filled).any()  # and never leave a pixel of the mask out
