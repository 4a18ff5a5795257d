"""Tests of the YOLO folder and of the category list of bimlabel_core.dataset.writer: OpenCV fills every
label back to its COCO mask, images are the dataset's own, and categories without labels are left out
with their ids kept."""

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from pycocotools import mask as mask_utils

from bimlabel_core.dataset.writer import DatasetSettings, read_dataset, write_dataset
from bimlabel_core.labels import coco
from tests.bimlabel_core.dataset.test_dataset_writer import CATEGORIES, _manifests, _write_batch

pytestmark = pytest.mark.filterwarnings("ignore:__array__ implementation:DeprecationWarning")

WITH_EMPTY = (*CATEGORIES, "scaffolding")  # no element of the test batches is scaffolding


def _yolo_masks(label_file: Path, width: int, height: int) -> dict[int, np.ndarray]:
    """Per class the union of the file's polygons, filled as ultralytics does (float32, then int)."""
    masks: dict[int, np.ndarray] = {}
    for line in label_file.read_text().splitlines():
        tokens = line.split()
        points = np.array(tokens[1:], np.float32).reshape(-1, 2) * np.array([width, height], np.float32)
        mask = masks.setdefault(int(tokens[0]), np.zeros((height, width), np.uint8))
        cv2.fillPoly(mask, [points.astype(np.int32)], 1)
    return masks


def test_opencv_fills_every_yolo_label_back_to_the_coco_masks_per_photo_and_class(tmp_path):
    out = tmp_path / "out"
    write_dataset("demo", _manifests(tmp_path, photos_per_date=9), DatasetSettings(categories=WITH_EMPTY, yolo=True),
                  out)
    data = yaml.safe_load((out / "yolo" / "data.yaml").read_text())
    document = read_dataset(out / "dataset")
    names = [c["name"] for c in sorted(document["categories"], key=lambda c: c["id"])]
    assert data["path"] == str(out / "yolo") and Path(data["path"]).is_absolute()
    assert {k: data[k] for k in ("train", "val", "test")} == {s: f"images/{s}" for s in ("train", "val", "test")}
    assert data["names"] == dict(enumerate(names)) and data["nc"] == len(names) == len(CATEGORIES)
    class_of = {c["id"]: names.index(c["name"]) for c in document["categories"]}
    compared = 0
    for split in ("train", "val", "test"):
        split_doc = coco.read_coco(out / "dataset" / "annotations" / f"instances_{split}.json")
        for image in split_doc["images"]:
            stem = os.path.splitext(image["file_name"])[0]
            label_file = out / "yolo" / "labels" / split / f"{stem}.txt"
            yolo_image = out / "yolo" / "images" / split / image["file_name"]
            assert os.path.samefile(yolo_image, out / "dataset" / "images" / split / image["file_name"])
            filled = _yolo_masks(label_file, image["width"], image["height"])
            expected: dict[int, np.ndarray] = {}
            for ann in split_doc["annotations"]:
                if ann["image_id"] == image["id"]:
                    k = class_of[ann["category_id"]]
                    expected[k] = expected.get(k, 0) | mask_utils.decode(ann["segmentation"])
            assert set(filled) == set(expected)
            for k, mask in expected.items():
                iou = (filled[k] & mask).sum() / (filled[k] | mask).sum()
                assert iou >= 0.98, (image["file_name"], names[k], iou)
                compared += 1
    assert compared > 20


def test_yolo_images_link_to_the_photos_as_the_dataset_does_never_hard_linking_a_users_photo(tmp_path):
    manifests = _manifests(tmp_path)
    for photos, link in (("copy", False), ("symlink", True)):
        out = tmp_path / photos
        write_dataset("demo", manifests, DatasetSettings(categories=CATEGORIES, yolo=True, photos=photos), out)
        for image in sorted((out / "yolo" / "images").rglob("IMG_*.jpg")):
            date, name = image.parent.name, image.name
            user_photo = Path(next(m["images_dir"] for m in manifests if m["date"] == date)) / name
            assert image.is_symlink() == link
            if link:
                assert os.readlink(image) == str(user_photo)
            else:
                assert not os.path.samefile(image, user_photo) and image.read_bytes() == user_photo.read_bytes()


def test_a_rerun_keeps_the_yolo_folder_rebuilds_it_when_a_file_is_gone_and_drops_it_when_switched_off(tmp_path):
    manifests, out = _manifests(tmp_path), tmp_path / "out"
    settings = DatasetSettings(categories=CATEGORIES, yolo=True)
    write_dataset("demo", manifests, settings, out)
    label_file = next((out / "yolo" / "labels").rglob("*.txt"))
    before = label_file.stat().st_mtime_ns
    write_dataset("demo", manifests, settings, out)
    assert label_file.stat().st_mtime_ns == before  # reused
    label_file.unlink()
    write_dataset("demo", manifests, settings, out)
    assert label_file.is_file()  # rebuilt
    write_dataset("demo", manifests, DatasetSettings(categories=CATEGORIES), out)
    assert not (out / "yolo").exists() and (out / "dataset").is_dir()


def test_categories_without_labels_are_left_out_with_the_others_ids_kept_unless_asked_for(tmp_path):
    manifests = _manifests(tmp_path)
    omitted, kept = tmp_path / "omitted", tmp_path / "kept"
    write_dataset("demo", manifests, DatasetSettings(categories=WITH_EMPTY), omitted)
    write_dataset("demo", manifests, DatasetSettings(categories=WITH_EMPTY, keep_empty_categories=True), kept)
    for split in ("train", "val", "test"):
        listed = coco.read_coco(omitted / "dataset" / "annotations" / f"instances_{split}.json")["categories"]
        assert [(c["id"], c["name"]) for c in listed] == [(1, "wall"), (2, "column"), (3, "slab")]
        every = coco.read_coco(kept / "dataset" / "annotations" / f"instances_{split}.json")["categories"]
        assert [(c["id"], c["name"]) for c in every] == [(1, "wall"), (2, "column"), (3, "slab"), (4, "scaffolding")]
    recorded = json.loads((omitted / "dataset" / "category_ids.json").read_text())
    assert [(r["id"], r["name"], r["listed"]) for r in recorded] == [
        (1, "wall", True), (2, "column", True), (3, "slab", True), (4, "scaffolding", False)]
    labels = read_dataset(omitted / "dataset")["annotations"]
    assert [r["annotations"] for r in recorded] == [sum(a["category_id"] == r["id"] for a in labels) for r in recorded]
    # the same labels, the same ids, in either listing
    every_label = read_dataset(kept / "dataset")["annotations"]
    assert [a["category_id"] for a in labels] == [a["category_id"] for a in every_label]


def test_photos_ultralytics_would_find_the_wrong_labels_for_are_refused_naming_them(tmp_path):
    photos = tmp_path / "photos" / "2015-06-26"
    photos.mkdir(parents=True)
    batch = _write_batch(tmp_path / "batches" / "b", photos, ["IMG_000.jpg", "IMG_000.png"])
    manifests = [{"date": "2015-06-26", "images_dir": str(photos), "batches": [str(batch)]}]
    for ratios in ((1.0, 0.0, 0.0), (0.5, 0.5, 0.0), (0.0, 0.5, 0.5)):  # in one split or in two
        settings = DatasetSettings(categories=CATEGORIES, yolo=True, ratios=ratios)
        with pytest.raises(ValueError, match=r"photos 2015-06-26/IMG_000.jpg and 2015-06-26/IMG_000.png would "
                                             r"share a YOLO label file"):
            write_dataset("demo", manifests, settings, tmp_path / "out")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == []  # nothing half-written
    nested = _write_batch(tmp_path / "batches" / "n", photos, ["images/IMG_001.jpg"])
    manifests = [{"date": "2015-06-26", "images_dir": str(photos), "batches": [str(nested)]}]
    with pytest.raises(ValueError, match=r"photo 2015-06-26/images/IMG_001.jpg lies in a folder named 'images'"):
        write_dataset("demo", manifests, settings, tmp_path / "out")
    write_dataset("demo", manifests, DatasetSettings(categories=CATEGORIES, ratios=(1.0, 0.0, 0.0)), tmp_path / "out")


def test_data_yaml_names_where_the_folder_lies_after_it_moved_whatever_its_characters(tmp_path):
    manifests = _manifests(tmp_path)
    settings = DatasetSettings(categories=CATEGORIES, yolo=True)
    first = tmp_path / "baustelle 🙂 \"süd\"" / "out"
    write_dataset("demo", manifests, settings, first)
    assert yaml.safe_load((first / "yolo" / "data.yaml").read_text(encoding="utf-8"))["path"] == str(first / "yolo")
    moved = tmp_path / "moved: [x]" / "out"
    moved.parent.mkdir()
    first.rename(moved)
    label_file = next((moved / "yolo" / "labels").rglob("*.txt"))
    before = label_file.stat().st_mtime_ns
    write_dataset("demo", manifests, settings, moved)
    data = yaml.safe_load((moved / "yolo" / "data.yaml").read_text(encoding="utf-8"))
    assert data["path"] == str(moved / "yolo") and label_file.stat().st_mtime_ns == before  # kept, re-pointed
    assert data["names"] == dict(enumerate(CATEGORIES))
