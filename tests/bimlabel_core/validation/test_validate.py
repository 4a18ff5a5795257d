"""Tests of bimlabel_core.validation (validate, report): matching, p_o (eq. 8-9), IoU, boundary F, reports."""

import json

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils
from scipy import ndimage

from bimlabel_core.validation.report import run_validate, write_validation_report
from bimlabel_core.validation.validate import boundary, boundary_f, validate_labels

H, W = 120, 160
CONTRACT_KEYS = {"count", "p_o_mean", "p_o_min", "p_o_max", "iou_mean"}


def _rect(y0, y1, x0, x1, shape=(H, W)):
    mask = np.zeros(shape, bool)
    mask[y0:y1, x0:x1] = True
    return mask


def _rle(mask):
    rle = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": list(rle["size"]), "counts": rle["counts"].decode("ascii")}


def _doc(images, categories=(("wall", 1), ("column", 2)), shape=(H, W)):
    """images: {file_name: [(mask or segmentation, category name, ifc_guid or None), ...]}."""
    cat_id = dict(categories)
    doc = {"images": [], "annotations": [], "categories": [{"id": i, "name": n} for n, i in categories]}
    for image_id, (name, labels) in enumerate(images.items(), start=1):
        doc["images"].append({"id": image_id, "file_name": name, "height": shape[0], "width": shape[1]})
        for seg, category, guid in labels:
            ann = {"id": len(doc["annotations"]) + 1, "image_id": image_id, "category_id": cat_id[category],
                   "segmentation": _rle(seg) if isinstance(seg, np.ndarray) else seg, "iscrowd": 0}
            if guid is not None:
                ann["ifc_guid"] = guid
            doc["annotations"].append(ann)
    return doc


def _one(auto_mask, manual_mask, **kwargs):
    result = validate_labels(_doc({"a.jpg": [(auto_mask, "wall", None)]}),
                             _doc({"a.jpg": [(manual_mask, "wall", None)]}), **kwargs)
    assert len(result.rows) == 1
    return result.rows[0]


def test_identical_auto_and_manual_give_p_o_and_iou_1_for_every_label():
    images = {"a.jpg": [(_rect(10, 60, 10, 40), "wall", "G1"), (_rect(20, 90, 80, 100), "column", "G2")],
              "b.jpg": [(_rect(0, 120, 0, 30), "wall", None)]}
    result = validate_labels(_doc(images), _doc(images))
    assert [r.p_o for r in result.rows] == [1.0, 1.0, 1.0]
    assert [r.iou for r in result.rows] == [1.0, 1.0, 1.0]
    assert [r.boundary_f for r in result.rows] == [1.0, 1.0, 1.0]
    s = result.summary()
    assert (s["count"], s["matched"], s["missed"], s["extra"]) == (3, 3, 0, 0)
    assert (s["p_o_mean"], s["p_o_min"], s["p_o_max"], s["iou_mean"]) == (1.0, 1.0, 1.0, 1.0)


def test_a_manual_label_twice_the_auto_label_gives_p_o_one_half():
    row = _one(auto_mask=_rect(10, 50, 10, 30), manual_mask=_rect(10, 50, 10, 50))
    assert (row.area_px, row.p_o, row.iou) == (1600, 0.5, 0.5)


def test_an_auto_label_twice_the_manual_label_gives_p_o_1_but_iou_one_half():
    row = _one(auto_mask=_rect(10, 50, 10, 50), manual_mask=_rect(10, 50, 10, 30))
    assert (row.area_px, row.p_o, row.iou) == (800, 1.0, 0.5)


def _cvat_forms(mask, corners):
    x0, y0, x1, y1 = corners
    return {"polygon": [[x0, y0, x1, y0, x1, y1, x0, y1]],
            "uncompressed_rle": {"size": [H, W], "counts": _uncompressed_counts(mask)},
            "compressed_rle": _rle(mask)}


def _uncompressed_counts(mask):
    flat = mask.flatten(order="F").astype(np.int8)
    change = np.flatnonzero(np.diff(np.concatenate([[0], flat, [1 - flat[-1]]])))
    counts = np.diff(np.concatenate([[0], change])).tolist()
    return counts if flat[0] == 0 else [0] + counts


@pytest.mark.parametrize("form", ["polygon", "uncompressed_rle", "compressed_rle"])
def test_cvat_manual_segmentations_give_the_analytic_p_o_of_a_rectangle(form):
    # manual: the rectangle x in [20, 140], y in [20, 100] (pixel corners); auto covers x in [50, 160)
    manual_mask = _rect(20, 100, 20, 140)
    seg = _cvat_forms(manual_mask, (20, 20, 140, 100))[form]
    auto = _doc({"a.jpg": [(_rect(20, 100, 50, 160), "wall", None)]})
    manual = _doc({"a.jpg": [(seg, "wall", None)]})
    manual["annotations"][0]["iscrowd"] = int(form == "uncompressed_rle")
    row = validate_labels(auto, manual).rows[0]
    assert row.p_o == pytest.approx(90 / 120, rel=0.01)
    assert row.iou == pytest.approx(90 * 80 / (140 * 80), rel=0.01)


def test_matching_by_ifc_guid_beats_a_better_iou_match():
    manual = _doc({"a.jpg": [(_rect(10, 50, 10, 50), "wall", "G1")]})
    auto = _doc({"a.jpg": [(_rect(10, 50, 10, 50), "wall", "G2"),  # IoU 1, another element
                           (_rect(10, 50, 30, 70), "wall", "G1")]})  # IoU 1/3, the same element
    result = validate_labels(auto, manual)
    row = result.rows[0]
    assert (row.auto_id, row.matched_by, row.ifc_guid) == (2, "ifc_guid", "G1")
    assert row.p_o == 0.5
    assert [(e.auto_id, e.ifc_guid) for e in result.extra] == [(1, "G2")]


def test_a_guid_match_needs_no_iou_and_may_cross_categories():
    manual = _doc({"a.jpg": [(_rect(0, 10, 0, 10), "wall", "G1")]})
    auto = _doc({"a.jpg": [(_rect(50, 60, 100, 110), "column", "G1")]})
    result = validate_labels(auto, manual)
    assert (result.rows[0].auto_id, result.rows[0].p_o) == (1, 0.0)
    assert result.summary()["category_mismatch"] == 1


def test_labels_without_guid_match_by_category_name_and_best_iou_and_unmatched_count_both_ways():
    manual = _doc({"a.jpg": [(_rect(10, 50, 10, 50), "Wall ", None), (_rect(60, 110, 60, 80), "column", None)]},
                  categories=(("Wall ", 7), ("column", 3)))  # other ids, a name as typed in CVAT
    auto = _doc({"a.jpg": [(_rect(10, 50, 20, 60), "wall", "G1"),  # IoU 0.6
                           (_rect(10, 50, 14, 54), "wall", "G2"),  # IoU 0.82: the match
                           (_rect(60, 110, 60, 80), "wall", "G3"),  # the column's pixels, wrong category
                           (_rect(0, 10, 140, 150), "column", "G4")]})  # no overlap
    result = validate_labels(auto, manual)
    wall, column = result.rows
    assert (wall.category, wall.auto_id, wall.matched_by, wall.ifc_guid) == ("wall", 2, "iou", "G2")
    assert (column.auto_id, column.p_o, column.iou, column.matched_by) == (None, 0.0, 0.0, "none")
    assert sorted(e.auto_id for e in result.extra) == [1, 3, 4]
    s = result.summary()
    assert (s["count"], s["matched"], s["missed"], s["extra"]) == (2, 1, 1, 3)
    assert s["per_category"]["column"] == {"count": 1, "matched": 0, "p_o_mean": 0.0, "iou_mean": 0.0,
                                           "precision_mean": None, "boundary_f_mean": 0.0}


def test_precision_sees_an_auto_label_that_also_covers_what_stands_in_front_where_p_o_does_not():
    manual = _doc({"a.jpg": [(_rect(10, 50, 10, 50), "wall", "G1"), (_rect(60, 70, 60, 70), "wall", "G2")]})
    auto = _doc({"a.jpg": [(_rect(10, 50, 10, 90), "wall", "G1"),  # the wall and the crane in front of it
                           (_rect(60, 70, 60, 70), "wall", "G2"),
                           (_rect(80, 90, 0, 10), "wall", "G3")]})  # no manual label: all of it wrong
    result = validate_labels(auto, manual)
    crane, exact = result.rows
    assert (crane.p_o, crane.iou, crane.precision) == (1.0, 0.5, 0.5)
    assert (exact.precision, exact.auto_area_px, exact.intersection_px) == (1.0, 100, 100)
    s = result.summary()
    assert s["precision_mean"] == 0.75 and s["p_o_mean"] == 1.0
    assert s["pixel_precision"] == (1600 + 100) / (3200 + 100 + 100)  # the extra label's pixels count too
    assert s["per_category"]["wall"]["precision_mean"] == 0.75


def test_an_iou_below_iou_match_min_is_no_match():
    auto, manual = _rect(10, 50, 10, 50), _rect(10, 50, 45, 85)  # IoU 5/75
    assert _one(auto, manual).auto_id is None
    assert _one(auto, manual, iou_match_min=0.05).p_o == pytest.approx(5 / 40)


def test_images_match_by_file_name_then_unique_base_name_and_one_sided_images_are_counted():
    label = [(_rect(10, 50, 10, 50), "wall", None)]
    auto = _doc({"a.jpg": label, "val/b.jpg": label, "d.jpg": label})
    manual = _doc({"./a.jpg": label, "task_1\\b.jpg": label, "c.jpg": label})
    result = validate_labels(auto, manual)
    assert result.image_pairs == (("a.jpg", "./a.jpg"), ("val/b.jpg", "task_1\\b.jpg"))
    s = result.summary()
    assert (s["images_matched"], s["images_matched_by_basename"]) == (2, 1)
    assert (s["images_only_in_auto"], s["images_only_in_manual"]) == (1, 1)
    assert (s["count"], s["extra"]) == (2, 0)


def test_an_image_without_manual_labels_counts_its_auto_labels_as_extra_and_has_no_means():
    result = validate_labels(_doc({"a.jpg": [(_rect(10, 50, 10, 50), "wall", "G1")]}), _doc({"a.jpg": []}))
    s = result.summary()
    assert (s["count"], s["extra"], s["p_o_mean"], s["per_category"]) == (0, 1, None, {})


@pytest.mark.parametrize("counts", [_rle(_rect(10, 50, 10, 50, (60, 80)))["counts"], "", "P", "~~"],
                         ids=["another_size", "empty", "unterminated", "not_leb128"])
def test_a_malformed_compressed_rle_is_a_value_error_naming_the_annotation(counts):
    # pycocotools itself would loop forever (counts short of h x w) or read past the string's end
    manual = _doc({"a.jpg": [(_rect(10, 50, 10, 50), "wall", None)]})
    manual["annotations"][0]["segmentation"]["counts"] = counts
    with pytest.raises(ValueError, match="manual: image .a.jpg., annotation 1: compressed RLE"):
        validate_labels(_doc({"a.jpg": [(_rect(10, 50, 10, 50), "wall", None)]}), manual)


def test_no_image_in_common_is_a_value_error():
    label = [(_rect(10, 50, 10, 50), "wall", None)]
    with pytest.raises(ValueError, match="no image file name in common"):
        validate_labels(_doc({"a.jpg": label}), _doc({"b.jpg": label}))


def test_an_image_of_another_size_is_a_value_error():
    label = [(_rect(10, 50, 10, 50), "wall", None)]
    with pytest.raises(ValueError, match="a.jpg"):
        validate_labels(_doc({"a.jpg": label}), _doc({"a.jpg": [(_rect(1, 5, 1, 5, (60, 80)), "wall", None)]},
                                                      shape=(60, 80)))


def test_min_area_px_leaves_small_manual_labels_out_of_the_statistics():
    images = {"a.jpg": [(_rect(10, 50, 10, 50), "wall", None), (_rect(60, 63, 60, 63), "column", None)]}
    result = validate_labels(_doc(images), _doc({"a.jpg": images["a.jpg"][:1]
                                                 + [(_rect(100, 103, 100, 103), "column", None)]}),
                             min_area_px=10)
    s = result.summary()
    assert (s["count"], s["excluded"], s["min_area_px"], s["p_o_min"]) == (1, 1, 10, 1.0)
    assert len(result.rows) == 2


def test_boundary_f_of_a_box_equals_the_davis_measure_on_the_whole_image():
    rng = np.random.default_rng(3)
    noise = ndimage.gaussian_filter(rng.random((H, W)), 6)
    manual = noise > np.quantile(noise, 0.7)
    auto = np.roll(manual, (2, -3), axis=(0, 1)) & ~_rect(40, 46, 0, W)
    tolerance = 2.0
    disk = np.hypot(*np.mgrid[-2:3, -2:3]) <= tolerance
    b_auto, b_manual = boundary(auto.astype(np.uint8)), boundary(manual.astype(np.uint8))
    precision = (b_auto & ndimage.binary_dilation(b_manual, disk)).sum() / b_auto.sum()
    recall = (b_manual & ndimage.binary_dilation(b_auto, disk)).sum() / b_manual.sum()
    row = _one(auto, manual, boundary_tolerance_px=tolerance)
    assert row.boundary_f == pytest.approx(2 * precision * recall / (precision + recall), abs=1e-12)
    assert row.iou == pytest.approx((auto & manual).sum() / (auto | manual).sum(), abs=1e-12)


def test_a_boundary_off_by_one_pixel_scores_f_1_within_the_tolerance_only():
    auto, manual = _rect(10, 50, 11, 51), _rect(10, 50, 10, 50)
    assert _one(auto, manual, boundary_tolerance_px=1).boundary_f == 1.0
    assert _one(auto, manual, boundary_tolerance_px=0).boundary_f < 1.0


def test_the_image_edge_is_no_boundary():
    whole = np.ones((H, W), np.uint8)
    assert not boundary(whole).any()
    assert boundary_f(whole, whole, 0) == 1.0


@pytest.mark.parametrize("content, problem", [("{not json", "not JSON"), ('{"images": []}', "not COCO"),
                                              ("[1, 2]", "not COCO")])
def test_run_validate_names_the_file_that_is_bad(tmp_path, content, problem):
    good = tmp_path / "auto.json"
    good.write_text(json.dumps(_doc({"a.jpg": []})))
    bad = tmp_path / "manual.json"
    bad.write_text(content)
    with pytest.raises(ValueError, match=problem) as caught:
        run_validate(good, bad, as_json=True)
    assert str(bad) in str(caught.value) and "\n" not in str(caught.value)


def test_run_validate_prints_one_json_object_or_a_table(tmp_path):
    labels = {"a.jpg": [(_rect(10, 50, 10, 50), "wall", "G1")]}
    auto, manual = tmp_path / "auto.json", tmp_path / "manual.json"
    auto.write_text(json.dumps(_doc(labels)))
    manual.write_text(json.dumps(_doc(labels)))
    text, code = run_validate(auto, manual, as_json=True)
    summary = json.loads(text)
    assert code == 0 and CONTRACT_KEYS <= set(summary) and summary["count"] == 1
    assert list(summary) == sorted(summary)
    text, code = run_validate(auto, manual, as_json=False)
    assert code == 0 and "p_o" in text and "wall" in text


def test_the_report_writes_json_markdown_histogram_and_outlined_thumbnails(tmp_path):
    auto = _doc({"a.jpg": [(_rect(10, 50, 10, 50), "wall", None), (_rect(60, 110, 60, 90), "column", None)]})
    manual = _doc({"a.jpg": [(_rect(10, 50, 14, 54), "wall", None), (_rect(60, 110, 100, 120), "column", None)]})
    photos = tmp_path / "photos"
    photos.mkdir()
    cv2.imwrite(str(photos / "a.jpg"), np.full((H, W, 3), 128, np.uint8))
    result = validate_labels(auto, manual)
    written = write_validation_report(result, tmp_path / "report", photos, worst=5, auto=auto, manual=manual)
    report = json.loads((tmp_path / "report" / "validation.json").read_text())
    assert report["count"] == 2 and len(report["labels"]) == 2
    assert {k: report[k] for k in result.summary()} == json.loads(json.dumps(result.summary()))
    histogram = cv2.imread(str(tmp_path / "report" / "p_o_histogram.png"))
    assert histogram is not None and histogram.shape[2] == 3
    thumbs = sorted((tmp_path / "report" / "worst").glob("worst_*.png"))
    assert [t.name for t in thumbs] == ["worst_01.png", "worst_02.png"]
    first = cv2.imread(str(thumbs[0]))
    assert (first == (0, 140, 255)).all(axis=2).any()  # the missed column's manual outline, orange
    assert "| 1 | a.jpg |" in (tmp_path / "report" / "validation.md").read_text()
    assert set(written) >= {tmp_path / "report" / n for n in ("validation.json", "validation.md")}
    assert not list((tmp_path / "report").glob(".*tmp*"))
