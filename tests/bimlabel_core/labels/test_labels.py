"""Tests of bimlabel_core.labels.element_labels: one-pass RLE/box/area extraction, box decoding, polygons, hull."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from pycocotools import mask as mask_utils

from bimlabel_core.labels import element_labels as lab
from bimlabel_core.render.base import visible_counts

pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")


def _coco_rle(mask: np.ndarray) -> dict:
    return mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))


def _assert_matches_pycocotools(index: np.ndarray) -> None:
    found = lab.extract_labels(index)
    elements = sorted(int(e) for e in np.unique(index[index >= 0]))
    assert sorted(found) == elements
    for element in elements:
        mask = index == element
        reference = _coco_rle(mask)
        label = found[element]
        assert label.counts == reference["counts"].decode("ascii")
        assert label.rle == {"size": list(index.shape), "counts": label.counts}
        np.testing.assert_array_equal(mask_utils.decode(label.rle), mask.astype(np.uint8))
        assert label.area_px == int(mask_utils.area(reference)) == int(mask.sum())
        assert list(label.bbox_xywh) == mask_utils.toBbox(reference).tolist()


@st.composite
def _index_buffers(draw):
    h = draw(st.integers(1, 24))
    w = draw(st.integers(1, 24))
    n = draw(st.integers(1, 5))
    block = draw(st.sampled_from([1, 1, 2, 5]))  # blocks make long runs that cross columns
    small = draw(arrays(np.int32, (-(-h // block), -(-w // block)), elements=st.integers(-1, n - 1)))
    return np.ascontiguousarray(np.repeat(np.repeat(small, block, 0), block, 1)[:h, :w])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_index_buffers())
def test_rle_box_and_area_equal_pycocotools_for_random_buffers(index):
    _assert_matches_pycocotools(index)


@pytest.mark.parametrize("shape", [(1, 1), (1, 37), (41, 1), (7, 13), (33, 17), (64, 48)])
def test_rle_is_byte_identical_to_pycocotools_for_odd_shapes(shape):
    rng = np.random.default_rng(sum(shape))
    index = rng.integers(-1, 6, shape).astype(np.int32)
    index[0, 0], index[-1, -1] = 2, 2  # an element on the first and the last pixel
    _assert_matches_pycocotools(index)


def test_element_touching_every_border_and_filling_the_frame():
    full = np.zeros((9, 11), np.int32)
    _assert_matches_pycocotools(full)
    label = lab.extract_labels(full)[0]
    assert label.bbox_xywh == (0, 0, 11, 9) and label.area_px == 99
    frame = np.full((9, 11), 3, np.int32)
    frame[1:-1, 1:-1] = -1
    _assert_matches_pycocotools(frame)


def test_a_run_crossing_a_column_boundary_spans_every_row_of_its_box():
    index = np.full((6, 4), -1, np.int32)
    index[4:, 1] = 5  # bottom of column 1 ...
    index[:1, 2] = 5  # ... continues at the top of column 2: one run in column-major order
    label = lab.extract_labels(index)[5]
    assert label.bbox_xywh == (1, 0, 2, 6)
    _assert_matches_pycocotools(index)


def test_an_element_split_by_an_occluder_gives_one_label_with_both_parts():
    index = np.full((20, 30), -1, np.int32)
    index[5:15, 2:28] = 1  # a wall
    index[:, 12:16] = 2  # a column in front of it
    found = lab.extract_labels(index)
    wall = found[1]
    decoded = mask_utils.decode(wall.rle).astype(bool)
    np.testing.assert_array_equal(decoded, index == 1)
    assert wall.bbox_xywh == (2, 5, 26, 10)


def test_a_ring_keeps_its_hole_in_the_rle():
    index = np.full((16, 16), -1, np.int32)
    index[2:14, 3:13] = 4
    index[6:10, 6:9] = -1  # a window through the wall
    ring = lab.extract_labels(index)[4]
    decoded = mask_utils.decode(ring.rle)
    assert not decoded[6:10, 6:9].any()
    np.testing.assert_array_equal(decoded.astype(bool), index == 4)


def test_counts_agree_with_the_renderer_bookkeeping():
    index = np.random.default_rng(3).integers(-1, 40, (50, 70)).astype(np.int32)
    found = lab.extract_labels(index)
    assert {e: label.area_px for e, label in found.items()} == visible_counts(index)


def test_empty_and_background_only_buffers_have_no_labels():
    assert lab.extract_labels(np.full((5, 4), -1, np.int32)) == {}
    assert lab.extract_labels(np.zeros((0, 4), np.int32)) == {}


def test_other_integer_dtypes_and_huge_element_ids_give_the_same_labels():
    index = np.random.default_rng(5).integers(-1, 4, (12, 9)).astype(np.int32)
    expected = lab.extract_labels(index)
    assert lab.extract_labels(index.astype(np.int16)) == expected
    shifted = np.where(index >= 0, index.astype(np.int64) + 2**40, -1)
    found = lab.extract_labels(shifted)
    assert sorted(found) == [e + 2**40 for e in sorted(expected)]
    for element, label in expected.items():
        assert found[element + 2**40].counts == label.counts
        assert found[element + 2**40].bbox_xywh == label.bbox_xywh


def test_a_non_integer_or_non_2d_buffer_is_rejected():
    with pytest.raises(ValueError, match="2-D integer"):
        lab.extract_labels(np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError, match="2-D integer"):
        lab.extract_labels(np.zeros((3, 3, 1), np.int32))


def test_decoding_over_the_box_gives_the_mask_inside_the_box():
    index = np.random.default_rng(8).integers(-1, 3, (30, 21)).astype(np.int32)
    for element, label in lab.extract_labels(index).items():
        crop, x0, y0 = lab.decode_box(label)
        x, y, w, h = label.bbox_xywh
        assert (x0, y0, crop.shape) == (x, y, (h, w))
        np.testing.assert_array_equal(crop, (index == element)[y:y + h, x:x + w])
        uncompressed = mask_utils.frPyObjects({"size": [30, 21], "counts": _runs(index == element)}, 30, 21)
        np.testing.assert_array_equal(lab.decode_box(uncompressed)[0], crop)


def _runs(mask: np.ndarray) -> list[int]:
    """Uncompressed COCO counts: alternating 0/1 run lengths down the columns, starting with 0s."""
    counts, value, length = [], 0, 0
    for pixel in mask.T.ravel():
        if pixel != value:
            counts.append(length)
            value, length = pixel, 0
        length += 1
    return counts + [length]


def test_decode_box_rejects_counts_that_do_not_cover_the_image():
    with pytest.raises(ValueError, match="sum"):
        lab.decode_box({"size": [4, 4], "counts": [3, 2]})


def test_the_convex_hull_of_a_rectangle_is_its_pixel_corners():
    index = np.full((10, 12), -1, np.int32)
    index[2:5, 3:9] = 0
    hull = lab.convex_hull(lab.extract_labels(index)[0])
    corners = sorted(zip(hull[0::2], hull[1::2], strict=True))
    assert corners == [(3.0, 2.0), (3.0, 5.0), (9.0, 2.0), (9.0, 5.0)]


def test_the_convex_hull_encloses_every_pixel_and_accepts_masks_and_rles():
    rng = np.random.default_rng(11)
    for _ in range(20):
        mask = rng.random((25, 31)) > 0.9
        if not mask.any():
            continue
        hull = lab.convex_hull(mask)
        assert len(hull) >= 8 and hull == lab.convex_hull(_rle_str(mask))
        inside = mask_utils.decode(mask_utils.merge(mask_utils.frPyObjects([hull], 25, 31))).astype(bool)
        assert inside[mask].all()


@pytest.mark.parametrize("density, dilate", [(0.05, False), (0.5, False), (0.95, False), (0.3, True)])
def test_the_convex_hull_is_the_hull_of_every_pixel_corner(density, dilate):
    """The hull works from a few candidate corners per column; the reference hulls all four corners
    of every pixel, vertex for vertex in OpenCV's order."""
    import cv2

    rng = np.random.default_rng(int(density * 100) + dilate)
    for _ in range(150):
        h, w = (int(v) for v in rng.integers(1, 40, 2))
        mask = rng.random((h, w)) < density
        if dilate:
            mask = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        if not mask.any():
            continue
        ys, xs = np.nonzero(mask)
        corners = np.concatenate([np.stack([xs + dx, ys + dy], axis=1) for dx in (0, 1) for dy in (0, 1)])
        reference = [float(v) for v in cv2.convexHull(corners.astype(np.int32)).reshape(-1)]
        assert lab.convex_hull(mask) == reference
        assert lab.convex_hull(_rle_str(mask)) == reference


def _rle_str(mask: np.ndarray) -> dict:
    rle = _coco_rle(mask)
    return {"size": rle["size"], "counts": rle["counts"].decode("ascii")}


def test_the_hull_of_an_empty_mask_is_empty():
    assert lab.convex_hull(np.zeros((4, 4), bool)) == []
